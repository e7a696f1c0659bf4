"""Training data: procedural multi-view renders with exact cameras (``rayinit.data.synthetic``)."""
