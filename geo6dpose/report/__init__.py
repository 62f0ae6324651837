"""What a reader sees of the runs: the tables, their labels, the paper's numbers, the book's tooling.

Presentation only (outside the run-cache fingerprint, :data:`geo6dpose.provenance.PRESENTATION_FOLDERS`):
editing a file here never invalidates a cached run.
"""
