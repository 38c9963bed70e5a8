"""LiSnowNet (Yu et al., IROS 2022), laid out like the ``liornet`` package.

- :mod:`snowbench.filters.lisnownet.filter`: the registered filter ``lisnownet`` (no torch at import);
- :mod:`snowbench.filters.lisnownet.model`: network, wavelets, pre-fill, loss, checkpoint loading;
- :mod:`snowbench.filters.lisnownet.train`: the trainer (``snowbench train lisnownet``, ``train_main``).

Importing this package imports the filter module only, so it does not import torch. The
shipped weights stay in ``filters/weights/`` (package ``snowbench.filters.weights``).
"""

from snowbench.filters.lisnownet.filter import (
    BACKENDS,
    DEFAULT_WEIGHTS,
    FEATURE_CHANNELS,
    LiSnowNet,
    default_tau,
    snow_rule,
)

__all__ = ["LiSnowNet", "snow_rule", "default_tau", "FEATURE_CHANNELS", "DEFAULT_WEIGHTS", "BACKENDS"]
