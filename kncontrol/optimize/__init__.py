"""Global optimisation of sampled objectives (paper §5.2).

:func:`kernel_sos_minimize` estimates the global minimum and the minimiser of
a function known only at sample points, by the kernel sum-of-squares method of
Rudi, Marteau-Ferey and Bach. Non-finite values and far-out values (above
``Q3 + 10 IQR``) are left out and counted; ``KernelSOSResult.checks`` lists
what ``success`` was checked against.

Modules: :mod:`~kncontrol.optimize.kernel_sos` (the entry point),
:mod:`~kncontrol.optimize.dual` (the damped Newton solver of the dual),
:mod:`~kncontrol.optimize.result` (:class:`KernelSOSResult`),
:mod:`~kncontrol.optimize.parameters` (automatic kernel scale and ``nu``),
:mod:`~kncontrol.optimize.checks`, :mod:`~kncontrol.optimize.interpolant`
and :mod:`~kncontrol.optimize.inputs`.
"""
from kncontrol.optimize.kernel_sos import kernel_sos_minimize
from kncontrol.optimize.parameters import default_kernel_scale, estimate_nu
from kncontrol.optimize.result import KernelSOSResult

__all__ = ["KernelSOSResult", "kernel_sos_minimize", "default_kernel_scale", "estimate_nu"]
