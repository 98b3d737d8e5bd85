"""Evaluation against a scene's ground truth: the observable surface, held-out views, quality against views."""
