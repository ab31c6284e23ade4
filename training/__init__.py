"""Training of the bundled default model on procedurally generated stereo scenes (not installed)."""
