"""Choosing activations: target maps, objective terms, and the problems built from them.

The problem description (terms over stages, :mod:`hydrostat.control.terms`)
is separate from how it is solved: the per-step QP
(:mod:`hydrostat.control.controller`), receding horizons and whole-movement
trajectory optimisation all read the same term objects.
"""
