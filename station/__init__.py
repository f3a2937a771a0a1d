"""nvbm station package."""

if __name__ != "nvbm.station":  # a bare `import station` from a checkout would cache numba kernels under that name
    raise ImportError("import nvbm.station, not station: the project's folders install as the nvbm package")
