"""fwm: factored world models for robotic pick-and-place on MuJoCo Warp, at scale on Ray.

This package holds the ``fwm`` command line; the work lives in ``sim``, ``training``,
``planning`` and ``cluster``.
"""
