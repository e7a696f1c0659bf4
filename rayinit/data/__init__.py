"""Training data: procedural multi-view renders with exact cameras (``rayinit.data.synthetic``)."""

STYLES = ("floating", "capture")  # scene styles of rayinit.data.synthetic (here: cheap to import)
