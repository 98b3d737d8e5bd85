"""Evaluation against a scene's ground truth: the observable surface, held-out views, exact surface metrics of a run.

Layer: above the sources and the metrics (it reads scenes and renders them), below the wiring (the run calls it);
the bench report, quality curves and oracle ceilings that need runs live in `scanfleet.flows`.
"""
