"""LIORNet: physics-guided self-supervised snow removal (Park & Shim; docs/sources.md#liornet).

Registered as snowbench filters through the public ``snowbench.filters`` entry point, exactly
as a third-party plugin would be. Importing this package does not import torch.
"""
