"""A toy learned method written from the template of docs/learned-methods.md (tests only).

A per-point logistic model on three features, trained supervised on the ``toy`` dataset. It
has the six modules every learned method of snowbench has (LiSnowNet in
``filters/lisnownet/``, LIORNet in ``liornet/``): ``networks``, ``losses``, ``model``,
``inference``, ``filter`` and ``train``. Importing the package imports no torch; the filter
imports it when it loads weights.
"""

MODULES = ("networks", "losses", "model", "inference", "filter", "train")
