"""The scene model: scene files and dicts read into a ``Scene``, checked."""
