"""Wendland, radial, linear-radial and product kernels, their serialisation, and their scales.

Modules: :mod:`~kncontrol.kernels.wendland` (the profiles), :mod:`~kncontrol.kernels.radial`
(:class:`RadialKernel`, :class:`LinearRadialKernel`), :mod:`~kncontrol.kernels.product`
(:class:`ProductKernel`), :mod:`~kncontrol.kernels.derivatives` (gradients and Hessians),
:mod:`~kncontrol.kernels.scales` (support radii). Every kernel has
``to_dict()`` and the classmethod ``from_dict(d)``; :func:`kernel_from_dict` rebuilds any of them.
"""
from __future__ import annotations

from kncontrol.kernels._common import KernelBase, kernel_from_dict
from kncontrol.kernels.wendland import Wendland, wendland_by_recursion, wendland_profile
from kncontrol.kernels.radial import LinearRadialKernel, RadialKernel
from kncontrol.kernels.product import ProductKernel
from kncontrol.kernels.derivatives import kernel_derivatives
from kncontrol.kernels.scales import (kernel_ridge_loo_residuals, loo_scale_search, pairwise_distance_quantile,
                                      scale_for_sparsity, sparsity)

__all__ = ["KernelBase", "LinearRadialKernel", "ProductKernel", "RadialKernel", "Wendland", "kernel_derivatives",
           "kernel_from_dict", "kernel_ridge_loo_residuals", "loo_scale_search", "pairwise_distance_quantile",
           "scale_for_sparsity", "sparsity", "wendland_by_recursion", "wendland_profile"]
