r"""Objective terms: the extension point of every activation problem.

A term turns CasADi expressions of one *stage* — a step of the movement, with
its activations and the target quantities they produce — into a cost, a
constraint or bounds. The same term objects serve three problems unchanged,
because they only ever see a :class:`StageContext`:

- the local QP of the tracking controller (one stage: this step);
- a receding horizon of N stages (the next N steps, linearised responses);
- the whole movement (every step, the nonlinear FE dynamics).

Objective of a problem with stages j = 0 … N−1 (OpenSim Moco's goals are the
model: an integrand, an endpoint part, a weight and a mode)::

    J = Σ_terms [ Σ_j ℓ(stage j) + ℓ_T(stage N−1) + ℓ_traj(all stages) ]

with the hooks ``_objective`` (ℓ, per stage), ``_terminal`` (ℓ_T) and
``_trajectory`` (ℓ_traj), plus ``_constraints`` and ``_bounds`` per stage.
A term with ``stages = "terminal"`` acts at the last stage only. Residual
terms (:class:`ResidualTerm`, e.g. :class:`MotionTarget`) give a vector r and
act as a cost (w/2) Σ W_r r² or, with ``mode="constraint"``, as the
constraint lower ≤ r ≤ upper.

Writing a term (the README shows one)::

    class PreferGGP(Term):
        def _objective(self, ctx):
            return -0.01 * ctx.a[ctx.index("GGP")]

Stage data are CasADi symbols, so a problem is built and its solver set up
once and only re-evaluated.

Per-step data. A term that needs numbers the stage does not carry (e.g. a
stiffness and its sensitivity to the activations at the current state)
declares them and fills them each step, and stays a QP term:

- ``step_parameters(m, k) -> {name: size}`` names the data and their sizes;
  the problem makes a parameter symbol of each, reachable in the hooks as
  ``ctx.step_data(self, name)`` (an SX column of that size);
- ``prepare(ls, a_prev) -> {name: values}`` is called once per step,
  before the QP, with the factorised step ``ls``
  (:class:`~hydrostat.fe.step.LinearisedStep`, its ``state``, ``disc`` and
  ``solve``) and the previous activations; whatever it returns becomes the
  parameters' values for that step. ``ctx.step_activations`` is that
  a_prev, the point the data were prepared about.

The local problem prepares them every step (:class:`StepData` does it for
every problem). A receding horizon prepares them once per re-plan from the
step it factorises at the current state, the same one its frozen
linearisation comes from, and gives every stage the same values and the
same ``ctx.step_activations`` (the re-plan's a_prev, not the stage's
``ctx.a_prev`` = a_{j−1}): a term's model at stage j is its first-order
model about the current state, frozen over the horizon like the motion
prediction. The whole-movement problem has no factorised step per stage
and refuses such a term by name.

Auxiliary variables. A term whose exact form needs decision variables
besides the activations (e.g. the bound t of a min–max criterion,
min t s.t. a_i ≤ t) declares them with ``variables(m, k) -> {name: (size,
lower, upper)}`` or ``{name: (size, lower, upper, scope)}``; the problem
appends them to its decision vector, and the hooks reach them as
``ctx.variable(self, name)``. Objective and constraints stay
quadratic/affine in (a, aux), so the problem stays a QP. ``scope`` says
what a variable belongs to in a problem of several stages: ``"stage"``
(the default) gives every stage its own copy, ``"horizon"`` one copy that
all stages of the horizon share; the local problem's one stage has one
copy either way. The local QP and the receding horizon's condensed QP
carry them; the whole-movement problem does not, and refuses such a term
by name. For the QP solvers, objectives must be at most
quadratic and constraints affine in the stage quantities, and smooth in them
(:func:`quadratic_in`: CasADi differentiates |·|, min, max, if_else and
comparisons piecewise, so such a term would pass for quadratic with the data
of one piece); a term that is not is refused by name. Ipopt accepts any
smooth term; a kink is written with auxiliary variables and constraints
(as :class:`~hydrostat.control.criteria.MinMax` does).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from .. import validate
from ..errors import HydrostatError


@dataclass
class Constraint:
    """lower ≤ expr ≤ upper, elementwise (use ±inf for one-sided)."""

    expr: ca.SX
    lower: np.ndarray
    upper: np.ndarray


@dataclass
class StageContext:
    r"""What a term may use at one stage. CasADi SX symbols and expressions of the shapes given.

    Stage j acts over [t_j, t_{j+1}] with activations a_j. ``velocity`` is the
    predicted velocity of the target rows over the stage, v_j = J_m u_{j+1},
    and ``position`` the target rows' position at its end, p_{j+1} =
    J_m q_{j+1}; both are expressions of the decision variables (affine in the
    activations in the local and horizon problems).
    """

    a: ca.SX
    """Activations of this stage (m,), decision variables."""
    a_prev: ca.SX
    """Activations of the previous stage (m,): a parameter at the first stage, a_{j−1} after."""
    velocity: ca.SX
    """Predicted target-row velocities over the stage, m/s (k,)."""
    position: ca.SX
    """Predicted target-row positions at the end of the stage, m (k,)."""
    velocity_target: ca.SX
    """Target velocity v*_j (k,) (parameter): the target path's central difference over the
    stage, plus the controller's position feedback at the first stage."""
    position_target: ca.SX
    """Target position p*(t_{j+1}) (k,) (parameter)."""
    exciter_names: tuple[str, ...]
    """Names of the m exciters, in the order of a."""
    max_force: np.ndarray
    """Total maximum force of each exciter, N (m,) (constant)."""
    target_labels: tuple[str, ...]
    """A name per target row, e.g. ``"338.x"`` (k,)."""
    target_nodes: np.ndarray
    """Node index of each target row (k,)."""
    target_axes: np.ndarray
    """Unit direction of each target row (k, 3)."""
    h: float = 0.01
    """Time step, s."""
    stage: ca.SX | int = 0
    """Stage index j (a parameter where one problem serves several stages)."""
    time: ca.SX | float = 0.0
    """t_j, the start of the stage, s (parameter)."""
    n_stages: int = 1
    """N, the number of stages of the problem (1 for the local QP)."""
    terminal: bool = True
    """Whether this is the last stage (the local QP's single stage is)."""
    problem: str = "local"
    """'local', 'horizon' or 'trajectory'."""
    _H_m: ca.SX | None = field(default=None, repr=False)
    _v_bar: ca.SX | None = field(default=None, repr=False)
    _step_data: dict | None = field(default=None, repr=False)
    _step_activations: ca.SX | None = field(default=None, repr=False)
    _variables: dict | None = field(default=None, repr=False)

    def variable(self, term: "Term", name: str) -> ca.SX:
        """The auxiliary decision variable ``name`` that ``term`` declared in ``variables`` (module doc)."""
        return self._declared(self._variables, term, name, "an auxiliary decision variable", "a variable",
                              "variables", "the local problem and the receding horizon")

    def step_data(self, term: "Term", name: str) -> ca.SX:
        """The per-step parameter ``name`` that ``term`` declared in ``step_parameters`` (module doc)."""
        return self._declared(self._step_data, term, name, "per-step data", "step data", "step_parameters",
                              STEP_DATA_PROVIDERS)

    @property
    def step_activations(self) -> ca.SX:
        """The activations the per-step data were prepared about (m,) (parameter): the step's a_prev, at
        every stage of a horizon (module doc, "Per-step data")."""
        if self._step_activations is None:
            raise HydrostatError(f"ctx.step_activations belongs to per-step data, which {STEP_DATA_PROVIDERS} "
                                 f"provide, not a {self.problem} problem")
        return self._step_activations

    def _declared(self, store, term, name, what, short, hook, providers):
        """A symbol a term declared in ``hook``, from ``store`` (None: this problem provides none)."""
        if store is None:
            raise HydrostatError(
                f"{type(term).__name__} needs {what} ({name!r}, declared in its {hook} hook), which {providers} "
                f"provide so far, not a {self.problem} problem")
        try:
            return store[(id(term), name)]
        except KeyError:
            raise HydrostatError(f"{type(term).__name__} asks for {short} {name!r} it did not declare in "
                                 f"{hook}") from None

    @property
    def m(self) -> int:
        return self.a.numel()

    @property
    def k(self) -> int:
        return self.velocity.numel()

    @property
    def velocity_error(self) -> ca.SX:
        """v*_j − v_j (k,): the velocity still to be produced (the paper's v̄ − H_m a)."""
        return self.velocity_target - self.velocity

    @property
    def position_error(self) -> ca.SX:
        """p*(t_{j+1}) − p_{j+1} (k,)."""
        return self.position_target - self.position

    @property
    def H_m(self) -> ca.SX:
        """Target response (k, m) of the local QP: v = J_m u₀ + H_m a (parameter)."""
        return self._local("H_m")

    @property
    def v_bar(self) -> ca.SX:
        """v* − J_m u₀ (k,) of the local QP (parameter)."""
        return self._local("v_bar")

    def _local(self, name: str):
        value = getattr(self, "_" + name)
        if value is None:
            raise HydrostatError(
                f"ctx.{name} exists only in the local one-step problem; in a {self.problem} problem a stage's "
                "velocity depends on earlier stages too. Write the term with ctx.velocity, ctx.velocity_error, "
                "ctx.position or ctx.position_error, which every problem provides")
        return value

    def index(self, name: str) -> int:
        """Position of exciter ``name`` in a; an unknown name lists the valid ones."""
        try:
            return self.exciter_names.index(name)
        except ValueError:
            raise HydrostatError(
                f"unknown muscle/exciter {name!r}; this model's exciters are: {', '.join(self.exciter_names)}"
            ) from None

    def vector(self, values: Mapping[str, float] | Sequence[float] | float, default: float) -> np.ndarray:
        """Per-exciter numbers from a scalar, a full sequence, or a {name: value} mapping."""
        if isinstance(values, Mapping):
            out = np.full(self.m, float(default))
            for name, v in values.items():
                out[self.index(name)] = float(v)
            return out
        arr = np.broadcast_to(np.asarray(values, dtype=float), (self.m,)) if np.ndim(values) == 0 else \
            np.asarray(values, dtype=float)
        if arr.shape != (self.m,):
            raise HydrostatError(f"expected {self.m} values (one per exciter: {', '.join(self.exciter_names)}), "
                                 f"got {arr.size}")
        return arr.copy()


#: the name terms have used since 0.1
TermContext = StageContext

STEP_DATA_PROBLEMS = ("the local controller (TrackingController)", "a receding horizon (HorizonController)")
"""The problems that provide per-step data (module doc), named in the refusals of the others."""
STEP_DATA_PROVIDERS = " and ".join(STEP_DATA_PROBLEMS)


class StepData:
    """The per-step data of a problem's terms (module doc, "Per-step data"): what they declared, how to
    prepare it from a factorised step, and its values as one parameter vector.

    The one place both the local problem and the receding horizon go through, so that a term's data are
    prepared alike in both.
    """

    def __init__(self, terms: Sequence["Term"], m: int, k: int):
        self.layout: list[tuple[Term, str, int]] = []
        """(term, name, size) of every declared datum, in term and declaration order."""
        for t in terms:
            for name, size in dict(t.step_parameters(m, k)).items():
                size = validate.integer(f"{type(t).__name__}.step_parameters()[{name!r}]", size,
                                        "number of entries of the step datum", minimum=1)
                self.layout.append((t, name, size))
        self.size = sum(size for _, _, size in self.layout)
        """Entries of the parameter vector :meth:`values` gives."""

    def __bool__(self) -> bool:
        return bool(self.layout)

    def symbols(self, vector: ca.SX) -> dict:
        """{(id(term), name): the datum's entries of ``vector``}, a symbol of :attr:`size` entries laid out as
        :meth:`values` fills it (what :meth:`StageContext.step_data` looks up)."""
        out, i = {}, 0
        for t, name, size in self.layout:
            out[(id(t), name)] = vector[i:i + size]
            i += size
        return out

    def prepare(self, ls, a_prev: np.ndarray) -> dict:
        """Every term's data for the step factorised in ``ls`` about ``a_prev``: {term: {name: values}}."""
        a_prev = np.asarray(a_prev, dtype=float)
        return {t: dict(t.prepare(ls, a_prev)) for t in dict.fromkeys(t for t, _, _ in self.layout)}

    def values(self, step_data: dict | None) -> np.ndarray:
        """The parameter vector (:attr:`size`,) of ``step_data`` ({term: {name: values}}, from :meth:`prepare`),
        checked against the declarations."""
        out = []
        for term, name, size in self.layout:
            values = (step_data or {}).get(term, {}).get(name)
            if values is None:
                raise HydrostatError(f"no step data {name!r} for {type(term).__name__}: pass step_data="
                                     "problem.prepare(ls, a_prev) (the controllers do)")
            values = np.ravel(np.asarray(values, dtype=float))
            if values.shape != (size,):
                raise HydrostatError(f"step data {name!r} of {type(term).__name__} has {values.size} entries, "
                                     f"declared {size}")
            out.append(values)
        return np.concatenate(out) if out else np.zeros(0)


@dataclass
class Contribution:
    objective: ca.SX
    constraints: list[Constraint] = field(default_factory=list)
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None


def checked_terms(terms) -> list["Term"]:
    """``terms`` as a list, refused when empty or when an entry is not a :class:`Term`."""
    terms = list(terms)
    if not terms:
        raise HydrostatError("an activation problem needs at least one term, e.g. MotionTarget()")
    for t in terms:
        if not isinstance(t, Term):
            raise HydrostatError(f"{t!r} is not a Term (hydrostat.control.terms): terms must subclass Term")
    return terms


MODES = ("cost", "constraint")
STAGES = ("all", "terminal")


class Term:
    """Base class. Public ``contribute`` calls the protected hooks a subclass overrides.

    Per stage: ``_objective`` (a scalar), ``_constraints`` (a list of
    :class:`Constraint`) and ``_bounds`` ((lower, upper) arrays, or None); at
    the last stage also ``_terminal`` (a scalar); over all stages at once
    ``_trajectory`` (a scalar from the list of stage contexts). Class
    attributes ``stages`` ('all' or 'terminal') and ``mode`` ('cost' or
    'constraint', where a subclass supports it) say where and how it acts.
    """

    stages: str = "all"
    mode: str = "cost"

    def contribute(self, ctx: StageContext) -> Contribution:
        """This term's part of stage ``ctx``: objective, constraints and bounds."""
        validate.choice(f"{type(self).__name__}.stages", self.stages, STAGES, "the stages a term acts at")
        if self.stages == "terminal" and not ctx.terminal:
            return Contribution(ca.SX(0))
        obj = self._scalar("_objective", self._objective(ctx))
        if ctx.terminal:
            obj = obj + self._scalar("_terminal", self._terminal(ctx))
        bounds = self._bounds(ctx)
        lower, upper = (None, None) if bounds is None else bounds
        return Contribution(obj, list(self._constraints(ctx) or []), lower, upper)

    def contribute_trajectory(self, stages: Sequence[StageContext]) -> ca.SX:
        """This term's whole-trajectory part (0 unless ``_trajectory`` says otherwise)."""
        return self._scalar("_trajectory", self._trajectory(list(stages)))

    def _scalar(self, hook: str, value) -> ca.SX:
        value = ca.SX(0) if value is None else ca.SX(value)
        if value.numel() != 1:
            raise HydrostatError(f"{type(self).__name__}.{hook} must return a scalar, got shape {value.shape}")
        return value

    def _objective(self, ctx: StageContext):
        return None

    def _terminal(self, ctx: StageContext):
        return None

    def _trajectory(self, stages: list[StageContext]):
        return None

    def _constraints(self, ctx: StageContext) -> list[Constraint]:
        return []

    def _bounds(self, ctx: StageContext):
        return None

    def step_parameters(self, m: int, k: int) -> dict[str, int]:
        """Names and sizes of the per-step data this term needs (module doc); none by default."""
        return {}

    def prepare(self, ls, a_prev: np.ndarray) -> dict[str, np.ndarray]:
        """Values of the per-step data for the step factorised in ``ls`` (module doc)."""
        return {}

    def variables(self, m: int, k: int) -> dict[str, tuple]:
        """Auxiliary decision variables {name: (size, lower, upper[, scope])} this term needs (module doc);
        none by default."""
        return {}

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({fields})"


VARIABLE_SCOPES = ("stage", "horizon")


@dataclass(frozen=True)
class Variable:
    """One auxiliary decision variable a term declared (module doc, "Auxiliary variables")."""

    term: "Term"
    name: str
    size: int
    lower: np.ndarray
    upper: np.ndarray
    scope: str


#: CasADi operations that are not smooth in their arguments: kinks (|·|, min, max), jumps (sign, floor,
#: comparisons, if_else) and their logic
_NONSMOOTH = frozenset(getattr(ca, f"OP_{name}") for name in (
    "FABS", "SIGN", "FMIN", "FMAX", "IF_ELSE_ZERO", "FLOOR", "CEIL", "FMOD", "REMAINDER", "COPYSIGN",
    "LT", "LE", "EQ", "NE", "NOT", "AND", "OR") if hasattr(ca, f"OP_{name}"))


def nonsmooth_in(expr: ca.SX, x: ca.SX, parameters: ca.SX) -> bool:
    """Whether ``expr`` applies a non-smooth operation (:data:`_NONSMOOTH`) to something that depends on the
    decision variables ``x`` (``parameters``: every other symbol it holds). CasADi differentiates such an
    expression piecewise, so Σ|a − a_prev| has a zero Hessian and would pass for quadratic, and its data at
    a = 0 (gradient sign(−a_prev)) are not the term. Read from the expression's instructions, tracking
    which work entries depend on x."""
    f = ca.Function("nonsmooth_probe", [x, parameters], [ca.vec(expr)])
    on_x: dict[int, bool] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op == ca.OP_OUTPUT:
            continue
        args, outs = f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            depends = args[0] == 0  # (input index, nonzero): input 0 is x
        else:
            depends = any(on_x.get(i, False) for i in args)
            if depends and op in _NONSMOOTH:
                return True
        for o in outs:
            on_x[o] = depends
    return False


def quadratic_in(objective: ca.SX, constraints: Sequence[ca.SX], x: ca.SX, parameters: ca.SX) -> bool:
    """Whether a term's objective is quadratic and its constraints affine in ``x`` (what a QP solver can
    take): smooth in x (:func:`nonsmooth_in`), a Hessian and a Jacobian that do not depend on x."""
    if any(ca.depends_on(ca.jacobian(e, x), x) for e in constraints) or ca.depends_on(ca.hessian(objective, x)[0], x):
        return False
    return not nonsmooth_in(ca.vertcat(objective, *constraints), x, parameters)


def declared_variables(terms: Sequence["Term"], m: int, k: int) -> list[Variable]:
    """The auxiliary variables of ``terms``, in term and declaration order, checked."""
    out = []
    for t in terms:
        for name, spec in dict(t.variables(m, k)).items():
            spec = tuple(spec)
            where = f"{type(t).__name__}.variables()[{name!r}]"
            if len(spec) not in (3, 4):
                raise HydrostatError(f"{where} = {spec!r}: expected (size, lower, upper) or (size, lower, upper, "
                                     "scope)")
            size = validate.integer(f"{where} size", spec[0], "number of entries of the variable", minimum=1)
            scope = spec[3] if len(spec) == 4 else "stage"
            validate.choice(f"{where} scope", scope, VARIABLE_SCOPES, "what the variable belongs to")
            lo = np.broadcast_to(np.asarray(spec[1], dtype=float), (size,)).copy()
            hi = np.broadcast_to(np.asarray(spec[2], dtype=float), (size,)).copy()
            if (lo > hi).any():
                raise HydrostatError(f"{where}: empty bounds, lower {lo.tolist()} > upper {hi.tolist()}")
            out.append(Variable(t, name, size, lo, hi, scope))
    return out


class ResidualTerm(Term):
    r"""A term from a residual vector r(stage): cost (w/2) Σ_r W_r r_r², or constraint lower ≤ r ≤ upper.

    Subclasses write ``_residual(ctx) -> (r, W)`` (W the row weights, or None
    for ones). ``mode="constraint"`` turns the same residual into the
    constraint ``lower ≤ r ≤ upper`` (default r = 0) at the stages the term
    acts at, e.g. exact tracking at the last stage of a horizon.
    """

    def _setup(self, weight: float, mode: str, stages: str, lower: float, upper: float):
        name = type(self).__name__
        self.weight = validate.nonnegative(f"{name}.weight", weight, "weight of the term in the objective")
        self.mode = validate.choice(f"{name}.mode", mode, MODES, "cost or constraint")
        self.stages = validate.choice(f"{name}.stages", stages, STAGES, "the stages a term acts at")
        self.lower = validate.real(f"{name}.lower", lower, "lower bound of the residual in constraint mode",
                                   minimum=-np.inf) if np.isfinite(lower) else -np.inf
        self.upper = validate.real(f"{name}.upper", upper, "upper bound of the residual in constraint mode") \
            if np.isfinite(upper) else np.inf
        if self.lower > self.upper:
            raise validate.ParameterError(f"{name}.lower", lower, f"≤ upper = {upper}", "residual bounds")

    def _residual(self, ctx: StageContext):
        raise NotImplementedError

    def _objective(self, ctx):
        if self.mode != "cost":
            return None
        r, w = self._residual(ctx)
        w = np.ones(r.numel()) if w is None else w
        return 0.5 * self.weight * ca.dot(w * r, r)

    def _constraints(self, ctx):
        if self.mode != "constraint":
            return []
        r, _ = self._residual(ctx)
        n = r.numel()
        return [Constraint(r, np.full(n, self.lower), np.full(n, self.upper))]


class MotionTarget(ResidualTerm):
    r"""(w/2) Σ_r W_r (v*_r − v_r)²: the paper's tracking term (velocity of the target rows).

    With ``quantity="position"`` it tracks positions instead, (w/2) Σ_r W_r
    (p*_r(t_{j+1}) − p_{j+1,r})², the natural choice over a horizon; position
    error is h × velocity error, so w_position = w_velocity / h² weighs one
    stage alike. ``node_weights`` maps target node index → weight and
    ``axis_weights`` gives (w_x, w_y, w_z); the row weight is
    W_r = w_node · Σ_i w_i d_{r,i}² (for axis-aligned rows the node's weight
    times the axis's). In the local QP, v* − v = v̄ − H_m a.
    """

    def __init__(self, weight: float = 1.0, node_weights: Mapping[int, float] | None = None,
                 axis_weights: Sequence[float] = (1.0, 1.0, 1.0), quantity: str = "velocity",
                 mode: str = "cost", stages: str = "all", lower: float = 0.0, upper: float = 0.0):
        self._setup(weight, mode, stages, lower, upper)
        self.quantity = validate.choice("MotionTarget.quantity", quantity, ("velocity", "position"),
                                        "the target quantity tracked")
        self.node_weights = {int(n): validate.nonnegative(f"MotionTarget.node_weights[{n}]", w, "weight of a node")
                             for n, w in dict(node_weights or {}).items()}
        self.axis_weights = tuple(validate.reals("MotionTarget.axis_weights", axis_weights, "weights of x, y, z",
                                                 minimum=0.0, shape=(3,)))

    def row_weights(self, ctx: StageContext) -> np.ndarray:
        known = {int(n) for n in np.asarray(ctx.target_nodes).ravel()}
        unknown = sorted(set(self.node_weights) - known)
        if unknown:  # (a weight for a point that is not a target would silently weigh nothing)
            listed = ", ".join(map(str, sorted(known)[:12])) + (", …" if len(known) > 12 else "")
            raise HydrostatError(f"MotionTarget.node_weights names {', '.join(map(str, unknown))}, which "
                                 f"{'is not a target point' if len(unknown) == 1 else 'are not target points'} "
                                 f"of this problem (its points: {listed})")
        w_node = np.array([self.node_weights.get(int(n), 1.0) for n in ctx.target_nodes])
        w_axis = np.asarray(ctx.target_axes) ** 2 @ np.asarray(self.axis_weights, dtype=float)
        return w_node * w_axis

    def _residual(self, ctx):
        r = ctx.velocity_error if self.quantity == "velocity" else ctx.position_error
        return r, self.row_weights(ctx)


class L2(Term):
    """(w/2) aᵀa: the paper's regulariser, spreading load over muscles."""

    def __init__(self, weight: float):
        self.weight = validate.nonnegative("L2.weight", weight, "weight of the regulariser (w/2)‖a‖²")

    def _objective(self, ctx):
        return 0.5 * self.weight * ca.dot(ctx.a, ctx.a)


def _weights(term: str, weights, default: float):
    """Check per-exciter weights (scalar, sequence or mapping) for finiteness and sign."""
    validate.nonnegative(f"{term}.default", default, "weight of exciters not named")
    if isinstance(weights, Mapping):
        return {n: validate.nonnegative(f"{term}.weights[{n!r}]", w, "weight of one exciter")
                for n, w in weights.items()}
    if np.ndim(weights) == 0:
        return validate.nonnegative(f"{term}.weights", weights, "weight of every exciter")
    return validate.reals(f"{term}.weights", weights, "one weight per exciter", minimum=0.0)


class WeightedL2(Term):
    """(1/2) Σ_i w_i a_i²; ``weights`` a scalar, one per exciter, or {name: w} (others ``default``)."""

    def __init__(self, weights, default: float = 0.0):
        self.weights, self.default = _weights("WeightedL2", weights, default), float(default)

    def _objective(self, ctx):
        w = ctx.vector(self.weights, self.default)
        return 0.5 * ca.dot(w * ctx.a, ctx.a)


class L1(Term):
    """Σ_i w_i |a_i| = Σ_i w_i a_i, because activations are bounded below by 0:
    favours few active muscles (sparse solutions). ``weights`` as in WeightedL2."""

    def __init__(self, weights=1.0, default: float = 0.0):
        self.weights, self.default = _weights("L1", weights, default), float(default)

    def _objective(self, ctx):
        return ca.dot(ctx.vector(self.weights, self.default), ctx.a)


class ActivationRate(Term):
    """(w/2) ‖a_j − a_{j−1}‖²: smooth activations in time (h-independent if w ∝ 1/h²)."""

    def __init__(self, weight: float):
        self.weight = validate.nonnegative("ActivationRate.weight", weight, "weight of (w/2)‖a − a_prev‖²")

    def _objective(self, ctx):
        d = ctx.a - ctx.a_prev
        return 0.5 * self.weight * ca.dot(d, d)


class Effort(Term):
    """(w/2) Σ_i (F_max,i a_i)²: effort in force units (N²), so strong muscles cost more per unit activation."""

    def __init__(self, weight: float):
        self.weight = validate.nonnegative("Effort.weight", weight, "weight of (w/2)Σ(F_max a)² in 1/N²")

    def _objective(self, ctx):
        f = ctx.max_force * ctx.a
        return 0.5 * self.weight * ca.dot(f, f)


class Bounds(Term):
    """Per-exciter activation bounds, e.g. ``Bounds(upper={"GGP": 0})`` for a paralysed muscle.

    Bounds of several terms intersect (largest lower, smallest upper).
    """

    def __init__(self, lower: Mapping[str, float] | None = None, upper: Mapping[str, float] | None = None):
        self.lower = {n: validate.real(f"Bounds.lower[{n!r}]", v, "lowest activation", minimum=0.0, maximum=1.0)
                      for n, v in dict(lower or {}).items()}
        self.upper = {n: validate.real(f"Bounds.upper[{n!r}]", v, "highest activation", minimum=0.0, maximum=1.0)
                      for n, v in dict(upper or {}).items()}

    def _bounds(self, ctx):
        return ctx.vector(self.lower, 0.0), ctx.vector(self.upper, 1.0)


def Paralysis(*names: str) -> Bounds:
    """The named exciters are held at zero activation (e.g. after nerve damage or resection)."""
    return Bounds(upper={n: 0.0 for n in names})
