"""Offscreen rendering of posed bodies (moderngl on EGL: Mesa's llvmpipe on CPU, a GPU's driver where one exists)."""
