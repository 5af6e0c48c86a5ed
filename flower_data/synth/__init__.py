"""Synthetic twins of the soup's source datasets, apart from the pipeline: ``twins`` writes them,
``specs`` holds the real releases' feature specs, ``values`` the value generators."""

from flower_data.synth.twins import *  # noqa: F403
from flower_data.synth.twins import __all__ as __all__
