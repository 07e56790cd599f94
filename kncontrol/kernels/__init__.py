"""Wendland, radial, linear-radial and product kernels, and their scales."""
from __future__ import annotations

from kncontrol.kernels.wendland import Wendland, wendland_by_recursion, RadialKernel, LinearRadialKernel, ProductKernel, kernel_from_params  # noqa: F401
from kncontrol.kernels.scales import pairwise_distance_quantile, scale_for_sparsity, sparsity, kernel_ridge_loo_residuals, loo_scale_search  # noqa: F401

__all__ = ["LinearRadialKernel", "ProductKernel", "RadialKernel", "Wendland", "kernel_from_params", "kernel_ridge_loo_residuals", "loo_scale_search", "pairwise_distance_quantile", "scale_for_sparsity", "sparsity", "wendland_by_recursion"]
