"""Pure-numpy manifold helpers: ``so3`` (hat/vee, exp/log, projection) and ``s2``.

Call them through their module, as manif and geomstats do::

    from geocbf_gym.geometry import so3, s2
    R = so3.exp(w)
    q = s2.normalize(x)

Every function accepts a leading batch axis: vectors have shape ``(..., 3)`` and matrices
``(..., 3, 3)``.  Nothing here imports gymnasium or any control code.
"""

from geocbf_gym.geometry import s2, so3

__all__ = ["s2", "so3"]
