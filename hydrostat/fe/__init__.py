"""The finite-element engine: mesh, tissue and fibre mechanics, the discretised step.

Everything here is anatomy-free: a :class:`~hydrostat.fe.model.Model` is a
hex mesh with a material, muscles and fixed nodes, and
:class:`~hydrostat.fe.step.Simulator` advances it by the linearised
backward-Euler step of SPEC §1. :mod:`hydrostat.fe.symbolic` gives the same
step as a CasADi residual with exact derivatives.
"""
