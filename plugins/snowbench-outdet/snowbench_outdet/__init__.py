"""snowbench-outdet: 3D-OutDet (Raisuddin et al., IEEE IV 2024) as a snowbench plugin.

Registers the filter ``outdet`` (entry point ``snowbench.filters``) and its trainer
(``snowbench.trainers``: ``snowbench train outdet``). Importing this package imports neither
torch nor numba; the network (:mod:`snowbench_outdet.model`) is imported on use. It uses only
snowbench's public API.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
