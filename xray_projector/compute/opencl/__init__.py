"""OpenCL: the device rule, programs and their cache, the projector, tessellation on the device."""
