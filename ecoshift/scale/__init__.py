"""Scale-out on Ray (optional extra ``scale``): evaluation grids, training sweeps, parallel
collection; log decoding's Ray path is :mod:`canlog.ray_decode`.

Nothing outside this package (and ``canlog.ray_decode``) imports Ray, and these modules import
it only inside the functions that run on Ray, so ``ecoshift --help`` and every serial command
work without the extra. See docs/scale.md.
"""
