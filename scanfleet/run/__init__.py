"""The wiring of a run: stage functions joined to the run store, iteration by iteration.

`dag` declares the cached stages (inputs, outputs, config sections, code modules of the cache key);
`context` holds the typed run context, map state and timing helper; `perception` and `planning` wrap
the stages of their side; `captures` are the frame sources of a run; `pipeline` walks the declared
stages; `rerun` re-runs a stored iteration's planning stages. Stages never import this package.
"""
