"""geo6dpose: training-free zero-shot 6D object pose from RGB-D (Geo6DPose).

``from geo6dpose import Geo6DPose`` is the API for your own object (:mod:`geo6dpose.api`); it is
imported on first use, so ``import geo6dpose.<module>`` stays as light as the module itself.
"""

__all__ = ["Geo6DPose", "ObjectPose"]


def __getattr__(name: str):
    if name in __all__:
        from geo6dpose import api

        return getattr(api, name)
    raise AttributeError(f"module 'geo6dpose' has no attribute {name!r}")
