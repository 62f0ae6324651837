"""Measurements about the method, not results of the paper: benchmarks, the crash-free sweep, the
crop/template consistency, the fidelity variants and the per-instance probe of the ablation pages.

Outside the run-cache fingerprint (:data:`geo6dpose.provenance.PRESENTATION_FOLDERS`).
"""
