"""LIORNet: physics-guided self-supervised snow removal (Park & Shim; docs/sources.md#liornet).

The filter ``liornet`` is a built-in of the registry (a lazy ``liornet.filter:LIORNetFilter``
entry in ``snowbench/registry.py``); the trainer, the study and ``snowbench pseudolabels`` come
through the public ``snowbench.trainers``, ``snowbench.studies`` and ``snowbench.commands``
entry points (pyproject.toml), as a plugin's would. Modules follow the template of
docs/learned-methods.md (``networks``, ``losses``, ``model``, ``inference``, ``filter``,
``train``, plus ``cli`` for the study). Importing this package does not import torch.
"""
