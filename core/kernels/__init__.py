"""Compute primitives: the compiled CPU loops (``draw``, ``raster``, ``score``, ``refine``),
thread-count-independent matrix products (``blas``), numerics and the allocator setting."""
