"""Suite reports: merge the plugin's per-process records into a JSON summary and a single
self-contained HTML page (traceability matrix, timings against spec, timeline plots).

It reads records only; it knows nothing of targets, links or pytest's internals.
"""

from rig.report.render import RunSummary, build_summary, render_run, update_latest

__all__ = ["RunSummary", "build_summary", "render_run", "update_latest"]
