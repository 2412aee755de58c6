"""Files: EXR (the OpenEXR package or the built-in codec), PNG previews, the geometry sidecar."""
