"""Global optimisation of sampled objectives (paper §5.2).

:func:`kernel_sos_minimize` estimates the global minimum and the minimiser of
a function known only at sample points, by the kernel sum-of-squares method of
Rudi, Marteau-Ferey and Bach. Non-finite values and far-out values (above
``Q3 + 10 IQR``) are left out and counted; ``KernelSOSResult.checks`` lists
what ``success`` was checked against.
"""
from kncontrol.optimize.kernel_sos import KernelSOSResult, default_kernel_scale, estimate_nu, kernel_sos_minimize

__all__ = ["KernelSOSResult", "kernel_sos_minimize", "default_kernel_scale", "estimate_nu"]
