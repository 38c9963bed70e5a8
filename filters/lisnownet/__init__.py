"""LiSnowNet (Yu et al., IROS 2022), laid out like the ``liornet`` package.

- :mod:`snowbench.filters.lisnownet.filter`: the registered filter ``lisnownet`` (no torch at import);
- :mod:`snowbench.filters.lisnownet.networks`: the network (wavelets, blocks, pre-fill);
- :mod:`snowbench.filters.lisnownet.losses`: the self-supervised loss;
- :mod:`snowbench.filters.lisnownet.model`: architecture records, building and loading checkpoints
  (snowbench's and the official code's); re-exports the public names of the three modules around it;
- :mod:`snowbench.filters.lisnownet.inference`: the inference copy and the residual of one image;
- :mod:`snowbench.filters.lisnownet.train`: the trainer (``snowbench train lisnownet``, ``train_main``).

The template every learned method follows is docs/learned-methods.md.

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
