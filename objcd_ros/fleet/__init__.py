"""``objcd fleet``: many drives folded into one map store, observed in parallel, written by one writer.

``work`` holds what a worker does (``DriveWorker``: the model once, then each drive's frames
into ``DriveReading``s, no store access) and what the writer does with a reading
(``apply_reading``: the map's association, evidence, candidates and one transaction, the same
code as ``objcd map update``). ``ray_runner`` is the only module that imports Ray (optional);
``commands`` is the CLI. See docs/fleet.md.
"""
