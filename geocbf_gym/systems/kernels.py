"""The compiled core: curves, the integrator and the env's step, written once as numba kernels.

Every formula of the simulation exists here once, as a scalar kernel compiled by numba
(``compilation.jit``: compiled on first use, then loaded from the on-disk cache).  A single env and a
native vector env call the same kernels, the single env with a batch of one, so sub-env i of a
vector env and a single env with the same seed follow the same bits by construction.

**System kernels.**  A system (``systems/point_mass.py``, ...) supplies six compiled functions,
all on a flat state ``x = [q (row-major), v]`` and the system's parameter array ``p``:

=====================================  ==========================================================
``derivative(x, u, p, out)``           ẋ = f(x, u) into ``out``
``project(x, p)``                      moves x back onto the manifold, in place
``rate_bound(x, u, duration, p)``      a bound on the angular speed the motion from x under the
                                       held u reaches within ``duration`` (0: exact at any speed)
``psi(x, c, p)``                       the configuration error Ψ(q, c), c a curve value
``errors(x, c, c_rate, c_accel, p,     the configuration-error interface for a moving point:
out)``                                 ``out = [Ψ, e_q, e_v, ė_q, drift, u_ff]``
``input_transpose(x, w, p, out)``      Bᵀw for ė_v = B u + drift
=====================================  ==========================================================

with e_q = d₁Ψ, e_v the velocity error, ė_v = B u + drift, and u_ff the input that makes the
point an exact trajectory (docs: the configuration-error interface, ``systems/base.py``).
Nothing assumes 3 inputs or 3 velocity components: the sizes come from the arrays (``nv``
velocities, ``m`` inputs).  The arguments a kernel only reads (:data:`READ_ARGUMENTS`: all but
``out``, and ``project``'s x) reach it typed read-only, from every generic kernel: so it is
compiled once per system, not once for the env's writable state and again for the shield's
read-only view of it, and a kernel that writes into an input does not compile.

**Generic kernels reach a system through a token.**  They take a first argument ``system``, a
:class:`SystemToken`, and call its kernels as methods: ``system.derivative(x, u, p, out)``,
``system.errors(...)``, and ``system.region_psi(kind, ...)``/``system.region_errors(kind, ...)``
for a region's error kind.  numba resolves each method to that system's kernel when it
compiles the generic kernel for the token's type (``overload_method``), so the call is direct
(LLVM inlines the small ones), and one specialisation per system is compiled and cached on
disk.  (Passing the kernels themselves as arguments would compile too, but numba keys a
function argument by the function object's address: the cache would miss in every new process
and gain a file each time.)  The token's key is a digest of the system's kernels and of all the
code they call (``SystemToken``), so an edited kernel never loads a stale cache entry.

**Curves** are parameter rows of ``CURVE_ROW`` numbers (``curves.py`` builds them): the kind
code, then the kind's parameters.  :func:`sample_curve` evaluates any kind (a pose of SE(3)
holds a point's row and a rotation's row, each ``_PART_ROW`` long); a region is a row of
``REGION_ROW`` numbers: its centre curve, its radius curve, its sign s, an active flag (0 for
an unused slot) and its **error kind**: which of the system's configuration errors measures
the distance to the centre (0: the system's own ``psi``/``errors``, the one a reference is
tracked with; 1, 2, ...: the ``region_errors`` pairs of its :class:`SystemKernels`, e.g. the
position and the attitude of a rigid body, whose centres are a point and a rotation).

**Calling a kernel from Python** through numba's dispatcher types every argument on every call
(microseconds for the envs' twenty-odd arrays); :func:`bind` compiles a kernel once for a
system's token and argument types and returns its native entry point, which costs a fraction
of that.

**The env's step kernels borrow their arrays** (``compilation.jit(borrows=True)``: compiled
without numba's reference counting, which put an atomic increment and decrement around every
array passed from kernel to kernel, 58 % of a vector step).  :func:`advance`, :func:`observe`
and :func:`step` read the env's packed arrays (:func:`pack`) once, at the top, borrowed too
(``compilation.BundleType``: numba's own struct counted a reference to each array read from
it, at every call); every kernel their loops call borrows.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numba
import numba.experimental.structref
import numpy as np

from geocbf_gym.systems.compilation import Bundle, BundleType, code_digest, jit

__all__ = [
    "CURVE_ROW",
    "HARMONIC",
    "MAX_ERROR_KINDS",
    "MAX_SUBSTEPS",
    "MAX_TURN_PER_SUBSTEP",
    "MODULATED",
    "POSE",
    "READ_ARGUMENTS",
    "REGION_ACTIVE",
    "REGION_CENTRE",
    "REGION_KIND",
    "REGION_RADIUS",
    "REGION_ROW",
    "REGION_SIGN",
    "ROTATION",
    "SCALAR",
    "SPHERICAL",
    "STATE_BOUND",
    "STEP_NONFINITE",
    "STEP_OK",
    "STEP_OUT_OF_RANGE",
    "STEP_TOO_FAST",
    "SYSTEM_KERNELS",
    "Bundle",
    "BundleType",
    "EnvArrays",
    "Scratch",
    "SystemToken",
    "advance",
    "advance_env",
    "bind",
    "conclude",
    "copy_into",
    "curve_sizes",
    "errors_size",
    "jit",
    "observe",
    "pack",
    "read_only",
    "region_centre",
    "region_radius",
    "rewards",
    "rk4_step",
    "sample_buffers",
    "sample_curve",
    "sample_scalar",
    "scratch",
    "step",
    "substep_count",
]

#: Largest rotation (rad) one RK4 substep may make: RK4's local error is then about
#: (0.1)⁵/120 ≈ 1e-7 relative, and the SO(3) projection converges in one or two steps.
MAX_TURN_PER_SUBSTEP = 0.1
#: Most RK4 substeps one control period may take.  A period that would need more (a body
#: spinning faster than ``MAX_SUBSTEPS · MAX_TURN_PER_SUBSTEP / Δ`` rad/s, 5000 rad/s at
#: Δ = 20 ms) is refused before integrating (``STEP_TOO_FAST``).
MAX_SUBSTEPS = 1000

# Curve kinds (the first entry of a curve row) and the row length: a pose holds a point's row and
# a rotation's row (``_PART_ROW`` each, the longest row of the other kinds) after its kind code.
SCALAR, HARMONIC, SPHERICAL, ROTATION, MODULATED, POSE = 0, 1, 2, 3, 4, 5
_PART_ROW = 36
CURVE_ROW = 1 + 2 * _PART_ROW
#: The fields of a region row, by offset: the centre's curve row, the radius's curve row (a
#: scalar curve), the sign s, the active flag (0 for an unused slot) and the error kind; read
#: the curves with :func:`region_centre` and :func:`region_radius`.
REGION_CENTRE, REGION_RADIUS = 0, CURVE_ROW
REGION_SIGN, REGION_ACTIVE, REGION_KIND = 2 * CURVE_ROW, 2 * CURVE_ROW + 1, 2 * CURVE_ROW + 2
REGION_ROW = REGION_KIND + 1
# Scratch sizes for curve samples (a pose's value is a 4×4 matrix, its rate 6 numbers).
_VALUE = 16
_RATE = 8


@jit(borrows=True)
def copy_into(source, target):
    """``target[:] = source`` for vectors, written as a loop: numba compiles a slice assignment
    between arrays with its shape-error formatting, seconds of compile time per process for a
    check these kernels never need (their sizes agree by construction)."""
    for j in range(source.shape[0]):
        target[j] = source[j]


@jit
def errors_size(nv, m):
    """Length of an ``errors`` output: Ψ, then e_q, e_v, ė_q, drift (nv each), then u_ff (m)."""
    return 1 + 4 * nv + m


# Status codes of a step, per env.
STEP_OK, STEP_TOO_FAST, STEP_NONFINITE, STEP_OUT_OF_RANGE = 0, 1, 2, 3
#: Largest magnitude a state entry may reach (a position in m, a speed, a rotation entry).  The
#: observation is float32 (largest value 3.4e38) and holds errors that grow up to quadratically
#: with the state (Ψ = ½|q − c|² on R³, |e_v|² in the reward): below 1e18 every one of them is
#: finite in float32 with a margin of 100, so an env refuses a start state or a step beyond it
#: (``STEP_OUT_OF_RANGE``) rather than return an observation holding inf.
STATE_BOUND = 1e18


# ----------------------------------------------------------------------------- systems
#: The names of a system's kernels (``SystemKernels``' fields), each a method of a token.
SYSTEM_KERNELS = ("derivative", "project", "rate_bound", "psi", "errors", "input_transpose")
#: Error kinds a system may offer: its own (kind 0) and at most three more.
MAX_ERROR_KINDS = 4


class SystemType(numba.types.Type):
    """The numba type of a :class:`SystemToken`: it names one system's kernels (by ``system_key``),
    so a generic kernel compiled for it calls them directly and numba's disk cache finds the
    compiled kernel again in a new process (a type equal by name, not by object identity)."""

    def __init__(self, key: str, label: str) -> None:
        self.system_key = key
        self.label = label
        super().__init__(name=f"System({key})")


numba.extending.register_model(SystemType)(numba.core.datamodel.models.OpaqueModel)


@numba.extending.unbox(SystemType)
def _unbox_system(typ, obj, c):
    return numba.extending.NativeValue(c.context.get_dummy_value())  # the type carries everything


_REGISTRY: dict[str, object] = {}


class SystemToken:
    """The argument through which a generic kernel reaches one system's kernels, as methods:
    ``system.derivative(x, u, p, out)``, ``system.errors(...)``, ... (the six of the module
    docstring) and ``system.region_psi(kind, x, c, p)``, ``system.region_errors(kind, ...)``
    for a region's error kind.  In compiled code each method is the system's kernel, chosen
    when the generic kernel is compiled for the token's type; in plain Python
    (``NUMBA_DISABLE_JIT=1``) the same calls run the kernels directly.

    ``key`` is :func:`~geocbf_gym.systems.compilation.code_digest` of the system's kernels and
    of the code that makes them methods (``_METHOD_CODE``): it changes whenever their compiled
    code could (an edit to them or to anything they call, in any file, or a constant they read
    from a closure or a global), and two systems with the same kernels share one key, so their
    generic kernels are compiled once."""

    def __init__(self, system_kernels) -> None:
        functions = system_kernels.compiled()
        module = getattr(functions[0], "py_func", functions[0]).__module__.rsplit(".", 1)[-1]
        key = f"{module}:{code_digest((*functions, *_METHOD_CODE))}"
        # The same key is the same machine code: the kernels first registered under it serve.
        self.kernels = _REGISTRY.setdefault(key, system_kernels)
        self.key = key
        self.numba_type = SystemType(key, label=module)
        for name in SYSTEM_KERNELS:
            setattr(self, name, getattr(self.kernels, name))

    def region_psi(self, kind, x, c, p):
        """Ψ of error kind ``kind`` between q and c (``kernels.psi`` for kind 0)."""
        return _kind_kernels(self.kernels, 0)[kind](x, c, p)

    def region_errors(self, kind, x, c, c_rate, c_accel, p, out):
        """The error interface of error kind ``kind`` for the moving point (c, ċ, c̈)."""
        _kind_kernels(self.kernels, 1)[kind](x, c, c_rate, c_accel, p, out)


@numba.extending.typeof_impl.register(SystemToken)
def _typeof_token(token, context):
    return token.numba_type


def _kind_kernels(system_kernels, index: int) -> tuple:
    """The system's kernels of entry ``index`` (0: Ψ, 1: errors) for each error kind it offers."""
    extra = tuple(pair[index] for pair in system_kernels.region_errors)
    if len(extra) >= MAX_ERROR_KINDS:
        raise ValueError(f"a system offers at most {MAX_ERROR_KINDS - 1} region error kinds besides its own")
    return ((system_kernels.psi, system_kernels.errors)[index], *extra)


def _kind_choice(choices: tuple):
    """A compiled ``choices[kind](*args)`` whose branches are the given kernels only (numba calls
    no function taken from a runtime tuple).  A kind past the last calls the last; a region's
    kind is checked against the system when its scenario is built.  Not cached on disk (the
    kernels that call it are), and inlined into its callers by LLVM: it is a branch or three."""
    head = choices[0]
    compiled = numba.njit(fastmath=False, no_cfunc_wrapper=True, forceinline=True, _nrt=False)
    if len(choices) == 1:
        return compiled(lambda kind, *args: head(*args))
    tail = _kind_choice(choices[1:])

    def choose(kind, *args):
        if kind == 0:
            return head(*args)
        return tail(kind - 1, *args)

    return compiled(choose)


@numba.extending.intrinsic
def _reading(typingctx, array):
    """``array`` itself, typed read-only (its data, not a copy)."""
    if not isinstance(array, numba.types.Array):
        return None
    result = array.copy(readonly=True)

    def codegen(context, builder, signature, args):
        return numba.core.imputils.impl_ret_borrowed(context, builder, result, args[0])

    return result(array), codegen


#: The arguments of each system kernel (the module docstring's table).
_ARGUMENTS = {
    "derivative": ("x", "u", "p", "out"),
    "project": ("x", "p"),
    "rate_bound": ("x", "u", "duration", "p"),
    "psi": ("x", "c", "p"),
    "errors": ("x", "c", "c_rate", "c_accel", "p", "out"),
    "input_transpose": ("x", "w", "p", "out"),
}
#: The arrays each system kernel only reads, by position: all but ``out`` and ``project``'s x
#: (which it writes) and ``rate_bound``'s duration (a number).  They reach it typed read-only,
#: so a kernel is compiled once, whether its caller's state is an env's own array or the
#: shield's read-only view of it (numba types the two apart), and a kernel that writes what it
#: should only read does not compile.
READ_ARGUMENTS = {
    name: tuple(j for j, a in enumerate(arguments) if a not in ("out", "duration") and (name, a) != ("project", "x"))
    for name, arguments in _ARGUMENTS.items()
}


def _method(name: str, kernel_of, leading: tuple = ()):
    """The overload of a :class:`SystemType` method that calls ``kernel_of(system type)`` with
    the arguments of the system kernel ``name`` (after ``leading`` ones), those it only reads
    passed through :func:`_reading`.  It is inlined at numba's IR level (``inline="always"``):
    it is one call, and compiled as a function of its own it would hold a copy of the system
    kernel's machine code for every argument types it is called with."""
    arguments = _ARGUMENTS[name]
    passed = [f"_reading({a})" if j in READ_ARGUMENTS[name] else a for j, a in enumerate(arguments)]
    parameters = ", ".join([*leading, *arguments])
    source = (
        f"def method(system, {parameters}):\n"
        f"    kernel = kernel_of(system)\n"
        f"    def call(system, {parameters}):\n"
        f"        return kernel({', '.join([*leading, *passed])})\n"
        f"    return call\n"
    )
    scope = {"kernel_of": kernel_of, "_reading": _reading}
    exec(source, scope)
    return scope["method"]


@functools.cache
def _kind_dispatch(system_key: str, index: int):
    """The kind dispatch of a system's region errors (index 1) or Ψ (0), made once: numba asks
    for it at every call site it types."""
    return _kind_choice(_kind_kernels(_REGISTRY[system_key], index))


def _system_kernel(name: str, system: SystemType):
    """The kernel ``name`` of the system that ``system`` (a :class:`SystemType`) names."""
    return getattr(_REGISTRY[system.system_key], name)


def _region_kernel(index: int, system: SystemType):
    """The kind dispatch of entry ``index`` (0: Ψ, 1: errors) of the system ``system`` names."""
    return _kind_dispatch(system.system_key, index)


for _name in SYSTEM_KERNELS:
    _kernel_of = functools.partial(_system_kernel, _name)
    numba.extending.overload_method(SystemType, _name, inline="always")(_method(_name, _kernel_of))
for _index, _name in enumerate(("psi", "errors")):
    _kernel_of = functools.partial(_region_kernel, _index)
    numba.extending.overload_method(SystemType, f"region_{_name}", inline="always")(
        _method(_name, _kernel_of, leading=("kind",))
    )

#: The code that makes a system's kernels the methods generic kernels call (the overloads
#: above): it is compiled into every generic kernel for every system, but no kernel names it
#: (``system`` is an argument), so the system tokens' key digests it with the system's kernels.
_METHOD_CODE = (
    _method,
    _reading._defn,
    _kind_choice,
    _kind_kernels,
    _kind_dispatch.__wrapped__,
    _system_kernel,
    _region_kernel,
    _unbox_system,
)


@jit
def sample_buffers():
    """Scratch ``(value, rate, accel)`` for :func:`sample_curve`, large enough for every kind."""
    return np.empty(_VALUE), np.empty(_RATE), np.empty(_RATE)


# ----------------------------------------------------------------------------- curves
@jit(always_inline=True, borrows=True)
def sample_scalar(params, t):
    """x, ẋ, ẍ of x(t) = offset + slope·t + amplitude·sin(frequency·t + phase), with those five
    parameters in ``params[0:5]`` (a slice of a curve row)."""
    offset, slope, amplitude, frequency, phase = params[0], params[1], params[2], params[3], params[4]
    if amplitude == 0.0:  # no oscillation (most centres and radii): skip the sine and cosine
        return offset + slope * t, slope, 0.0
    arg = frequency * t + phase
    s = amplitude * math.sin(arg)
    return offset + slope * t + s, slope + amplitude * frequency * math.cos(arg), -frequency * frequency * s


@jit(always_inline=True, borrows=True)
def _rotate(frame, x0, x1, x2, out):
    """out[0:3] = F x for the 3×3 matrix F stored row-major in ``frame[0:9]``."""
    out[0] = frame[0] * x0 + frame[1] * x1 + frame[2] * x2
    out[1] = frame[3] * x0 + frame[4] * x1 + frame[5] * x2
    out[2] = frame[6] * x0 + frame[7] * x1 + frame[8] * x2


# The curve helpers take the part of a row, and of the outputs, they work on as slices: each
# reads its own entries from 0, whichever kind or pose part it serves.
@jit(always_inline=True, borrows=True)
def _sample_part(row, t, value, rate, accel, derivatives):
    """Sample the curve of every kind but a pose whose row is ``row`` (from its kind code), into
    ``value``, and with ``derivatives`` into ``rate`` and ``accel`` too (from their first entries).

    Without them nothing is written to ``rate`` and ``accel``, and the sine or cosine only the
    derivatives need is not computed: every caller passes the flag as a constant and the
    function is inlined, so LLVM drops that code (the env's substep checks need the value alone,
    ``_constraint``)."""
    kind = int(row[0])
    if kind == SCALAR:
        x, x_d, x_dd = sample_scalar(row[1:6], t)
        value[0] = x
        if derivatives:
            rate[0], accel[0] = x_d, x_dd
    elif kind == HARMONIC:
        # c_k(t) = offset_k + amplitude_k sin(frequency_k t + phase_k), one scalar row per axis.
        for k in range(3):
            x, x_d, x_dd = sample_scalar(row[1 + 5 * k : 6 + 5 * k], t)
            value[k] = x
            if derivatives:
                rate[k], accel[k] = x_d, x_dd
    elif kind == MODULATED:
        # c_k(t) = A_k(t) B_k(t), two scalar rows per axis: c̈ = Ä B + 2 Ȧ Ḃ + A B̈.
        for k in range(3):
            a, a_d, a_dd = sample_scalar(row[1 + 10 * k : 6 + 10 * k], t)
            b, b_d, b_dd = sample_scalar(row[6 + 10 * k : 11 + 10 * k], t)
            value[k] = a * b
            if derivatives:
                rate[k] = a_d * b + a * b_d
                accel[k] = a_dd * b + 2.0 * a_d * b_d + a * b_dd
    elif kind == SPHERICAL:
        # frame · [sin θ cos φ, sin θ sin φ, cos θ] with θ = polar(t), φ = azimuth(t).
        th, th_d, th_dd = sample_scalar(row[1:6], t)
        ph, ph_d, ph_dd = sample_scalar(row[6:11], t)
        st, ct, sp, cp = math.sin(th), math.cos(th), math.sin(ph), math.cos(ph)
        frame = row[11:20]
        _rotate(frame, st * cp, st * sp, ct, value)
        if derivatives:
            a, b, c = th_d * th_d + ph_d * ph_d, 2.0 * th_d * ph_d, th_d * th_d
            _rotate(frame, ct * cp * th_d - st * sp * ph_d, ct * sp * th_d + st * cp * ph_d, -st * th_d, rate)
            _rotate(
                frame,
                -st * cp * a - ct * sp * b + ct * cp * th_dd - st * sp * ph_dd,
                -st * sp * a + ct * cp * b + ct * sp * th_dd + st * cp * ph_dd,
                -ct * c - st * th_dd,
                accel,
            )
    else:
        # R0 exp(θ hat(n)) = R0 + sin θ R0K + (1 − cos θ) R0K² (Rodrigues), Ω = θ̇ n, Ω̇ = θ̈ n.
        th, th_d, th_dd = sample_scalar(row[1:6], t)
        s, c1 = math.sin(th), 1.0 - math.cos(th)
        for k in range(9):
            value[k] = row[6 + k] + s * row[15 + k] + c1 * row[24 + k]
        if derivatives:
            for k in range(3):
                rate[k] = th_d * row[33 + k]
                accel[k] = th_dd * row[33 + k]


@jit(always_inline=True, borrows=True)
def sample_curve(row, t, value, rate, accel):
    """Value, first and second derivative of the curve ``row`` at time t (module docstring).

    Scalars write one entry of each; points of R³ and S² three (ambient derivatives); rotations
    R_c row-major (nine) with the body rate Ω_c and Ω̇_c (three each); poses of SE(3) the 4×4
    matrix [[R, p], [0, 1]] row-major (sixteen) with (ṗ, Ω) and (p̈, Ω̇) (six each)."""
    _sample(row, t, value, rate, accel, True)


@jit(always_inline=True, borrows=True)
def _sample(row, t, value, rate, accel, derivatives):
    """:func:`sample_curve`, with the derivatives only if ``derivatives`` (``_sample_part``)."""
    if int(row[0]) != POSE:
        _sample_part(row, t, value, rate, accel, derivatives)
        return
    # The rotation into value[0:9] and the point into value[12:15], then moved into place
    # back to front (every entry moves to an index at least its own).
    _sample_part(row[1 + _PART_ROW :], t, value, rate[3:], accel[3:], derivatives)
    _sample_part(row[1:], t, value[12:], rate, accel, derivatives)
    p0, p1, p2 = value[12], value[13], value[14]
    for k in range(2, -1, -1):
        for j in range(2, -1, -1):
            value[4 * k + j] = value[3 * k + j]
    value[3], value[7], value[11] = p0, p1, p2
    value[12], value[13], value[14], value[15] = 0.0, 0.0, 0.0, 1.0


@jit(borrows=True)
def curve_sizes(row):
    """``(value entries, rate entries)`` of a sample of the curve ``row``: what the kind writes."""
    kind = int(row[0])
    if kind == SCALAR:
        return 1, 1
    if kind == ROTATION:
        return 9, 3
    if kind == POSE:
        return 16, 6
    return 3, 3


@jit
def sample_values(row, times, values):
    """The value of the curve ``row`` at every time: ``values[j]`` (flat) at ``times[j]``."""
    value, rate, accel = sample_buffers()
    for j in range(times.shape[0]):
        sample_curve(row, times[j], value, rate, accel)
        for k in range(values.shape[1]):
            values[j, k] = value[k]


@jit(always_inline=True, borrows=True)
def region_centre(region, t, value, rate, accel):
    """The centre c(t), ċ, c̈ of the region row ``region`` into ``value``, ``rate``, ``accel``."""
    sample_curve(region[REGION_CENTRE:REGION_RADIUS], t, value, rate, accel)


@jit(always_inline=True, borrows=True)
def region_radius(region, t):
    """b(t), ḃ, b̈ of the region row ``region`` (its radius, a scalar curve)."""
    return sample_scalar(region[REGION_RADIUS + 1 : REGION_RADIUS + 6], t)  # after the radius curve's kind code


# ----------------------------------------------------------------------------- integrator
@jit(borrows=True)
def rk4_step(system, x, u, p, dt, k1, k2, k3, k4, stage):
    """One classical Runge–Kutta step of ẋ = f(x, u) with u held, then the projection, in place.

    RK4 leaves the manifold by O(dt⁵) per step; the projection removes that, so the drift stays
    at rounding level however many steps are taken."""
    n = x.shape[0]
    half = 0.5 * dt
    system.derivative(x, u, p, k1)
    for j in range(n):
        stage[j] = x[j] + half * k1[j]
    system.derivative(stage, u, p, k2)
    for j in range(n):
        stage[j] = x[j] + half * k2[j]
    system.derivative(stage, u, p, k3)
    for j in range(n):
        stage[j] = x[j] + dt * k3[j]
    system.derivative(stage, u, p, k4)
    sixth = dt / 6.0
    for j in range(n):
        x[j] = x[j] + sixth * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
    system.project(x, p)


@jit(borrows=True)
def substep_count(system, x, u, p, period, minimum):
    """``max(minimum, ⌈ω̄ Δ / MAX_TURN_PER_SUBSTEP⌉)`` with ω̄ the system's rate bound over the
    period, so that no substep turns the body by more than ``MAX_TURN_PER_SUBSTEP``; −1 where
    that would take more than ``MAX_SUBSTEPS`` (or the bound is not finite)."""
    turn = system.rate_bound(x, u, period, p) * (period / MAX_TURN_PER_SUBSTEP)
    if not turn <= MAX_SUBSTEPS:  # also catches NaN
        return -1
    return max(minimum, math.ceil(turn))


@jit(always_inline=True, borrows=True)
def _constraint(system, x, region, t, p, value, rate, accel, derivatives):
    """The constraint g = s (b(t) − Ψ(q, c(t))) of one region row (+inf for an unused slot);
    the centre's sample at t is left in ``value``, and with ``derivatives`` its rate and second
    derivative in ``rate``, ``accel`` (``_sample_part``: the substep checks need none)."""
    if region[REGION_ACTIVE] == 0.0:
        return np.inf
    _sample(region[REGION_CENTRE:REGION_RADIUS], t, value, rate, accel, derivatives)
    b = region_radius(region, t)[0]
    return region[REGION_SIGN] * (b - system.region_psi(int(region[REGION_KIND]), x, value, p))


class Scratch(NamedTuple):
    """Work arrays of the env's and the shield's kernels, made once with the arrays they serve
    (:func:`scratch`) rather than in every call: an allocation in a kernel costs about 150 ns,
    and a single env's step took thirteen."""

    value: np.ndarray  #: a curve sample's value, rate and second derivative (:func:`sample_buffers`)
    rate: np.ndarray
    accel: np.ndarray
    errors: np.ndarray  #: a system's ``errors`` output (:func:`errors_size`)
    work: np.ndarray  #: (nv,) velocity-sized scratch
    stages: np.ndarray  #: (6, nx): RK4's k1, k2, k3, k4, its stage, and the state advanced
    applied: np.ndarray  #: (m,) the plant's input over a period (:func:`advance`)


def scratch(nx: int, nv: int, m: int) -> Scratch:
    """The :class:`Scratch` of a system with nx state entries, nv velocities and m inputs."""
    return Scratch(*sample_buffers(), np.empty(errors_size(nv, m)), np.empty(nv), np.empty((6, nx)), np.empty(m))


class EnvArrays(NamedTuple):
    """The arrays of N envs of one system that :func:`advance`, :func:`observe` and :func:`step`
    read and write; row i of each is env i (``envs/base.py``'s ``EnvKernels`` holds them)."""

    X: np.ndarray  #: (N, nx) flat states, advanced in place
    U: np.ndarray  #: (N, m) the inputs held over the period
    D: np.ndarray  #: (N, m) the plant's input disturbance over the period (0 without one)
    gain: np.ndarray  #: (N,) the plant's input gain 1/s, s its mass and inertia scale (1 for the model)
    A: np.ndarray  #: (N, m) the actions in [−1, 1]ᵐ (for the reward)
    p: np.ndarray  #: the system's parameters
    nv: int  #: velocity coordinates (the configuration has nx − nv entries)
    regions: np.ndarray  #: (N, K, REGION_ROW)
    references: np.ndarray  #: (N, CURVE_ROW)
    steps: np.ndarray  #: (N,) int, control periods taken
    horizon: np.ndarray  #: (N,) episode horizons (s), for the observation's t / T
    weights: np.ndarray  #: (3,) the reward's (w_Ψ, w_v, w_a)
    stepping: np.ndarray  #: (N,) bool, the envs to advance
    g_min: np.ndarray  #: (N, K) out: least g of each region over the substeps
    status: np.ndarray  #: (N,) int out: a ``STEP_*`` code
    times: np.ndarray  #: (N,) the times observed
    obs: np.ndarray  #: (N, observation size) float32 out
    g: np.ndarray  #: (N, K) out: g at the observed time (+inf in unused slots)
    tracking: np.ndarray  #: (N, 2) out: (Ψ, |e_v|²) for the reward
    reward: np.ndarray  #: (N,) out
    scratch: Scratch  #: the kernels' work arrays


@jit(borrows=True, separate=True)
def advance(system, env, period, minimum):
    """One control period for every env i with ``env.stepping[i]`` (:class:`EnvArrays`): X[i]
    advanced in place under the held input U[i] (the plant receives (U[i] + D[i]) gain[i]: its
    disturbance and its mass scale, ``envs/base.py``), g_min[i] the least g of each region over the
    substeps, status[i] a ``STEP_*`` code (:func:`advance_env`)."""
    for i in range(env.X.shape[0]):
        advance_env(system, env, i, period, minimum)


@jit(borrows=True, separate=True)
def advance_env(system, env, i, period, minimum):
    """:func:`advance` for env i alone (the shield's verified hold integrates one env again,
    ``control/safety_filter.py``).  An env that cannot be integrated (too fast, the state or g
    became non-finite, or a state entry passed ``STATE_BOUND``) keeps its row: X[i] is written
    only when the whole period succeeded.

    The substeps of env i are Δ/n_i with n_i from :func:`substep_count`; substep j ends at
    t0 + jΔ/n_i, the last one exactly at the next control instant (steps[i] + 1)Δ."""
    X, U, p, regions, steps, g_min, status = env.X, env.U, env.p, env.regions, env.steps, env.g_min, env.status
    nx = X.shape[1]
    stages = env.scratch.stages
    k1, k2, k3, k4, stage, x = stages[0], stages[1], stages[2], stages[3], stages[4], stages[5]
    value, rate, accel, w = env.scratch.value, env.scratch.rate, env.scratch.accel, env.scratch.applied
    D, gain = env.D, env.gain
    n_regions = regions.shape[1]
    status[i] = STEP_OK
    if not env.stepping[i]:
        return
    for j in range(w.shape[0]):
        # Exact for the model's plant (D = 0, gain = 1): u + 0 and u * 1 keep u's bits.
        w[j] = (U[i, j] + D[i, j]) * gain[i]
    n = substep_count(system, X[i], w, p, period, minimum)
    if n < 0:
        status[i] = STEP_TOO_FAST
        return
    copy_into(X[i], x)
    dt = period / n
    t0 = steps[i] * period
    t_next = (steps[i] + 1) * period
    for k in range(n_regions):
        g_min[i, k] = np.inf
    for j in range(1, n + 1):
        rk4_step(system, x, w, p, dt, k1, k2, k3, k4, stage)
        t = t0 + j * dt if j < n else t_next
        for k in range(n_regions):
            g_min[i, k] = min(g_min[i, k], _constraint(system, x, regions[i, k], t, p, value, rate, accel, False))
    # A NaN compares False with everything, so a lost state would read as "no violation":
    # one sum propagates any NaN or inf of the state or of an active g.
    total = 0.0
    largest = 0.0
    for j in range(nx):
        total += x[j]
        largest = max(largest, abs(x[j]))
    for k in range(n_regions):
        if regions[i, k, REGION_ACTIVE] != 0.0:
            total += g_min[i, k]
    if not math.isfinite(total):
        status[i] = STEP_NONFINITE
        return
    if largest > STATE_BOUND:
        status[i] = STEP_OUT_OF_RANGE
        return
    copy_into(x, X[i])


@jit(borrows=True)
def _write_point(row, at, value, rate, sizes, nc, nv):
    """A moving point's value and rate (``sizes``: the entries its curve kind has) into ``row``
    from ``at``, each zero-padded to the nc and nv entries of the system's own configuration and
    velocity (a position centre of a rigid body has fewer); the next index."""
    n_value, n_rate = sizes
    for j in range(nc):
        row[at + j] = value[j] if j < n_value else 0.0
    for j in range(nv):
        row[at + nc + j] = rate[j] if j < n_rate else 0.0
    return at + nc + nv


@jit(borrows=True, separate=True)
def observe(system, env):
    """The observation of every env (``envs/base.py``) at its time ``env.times[i]``
    (:class:`EnvArrays`), its g (+inf in unused slots) and its tracking errors
    ``tracking[i] = (Ψ, |e_v|²)`` for the reward.

    Layout: x, the reference's value and rate, Ψ, e_q, e_v, per region slot c, ċ (zero-padded to
    the configuration's and velocity's sizes), b, ḃ, s, the active flag and g (all zero in an
    unused slot), then t / horizon.  The configuration has nx − nv entries, as do the curve
    values."""
    X, p, nv, regions, references = env.X, env.p, env.nv, env.regions, env.references
    times, horizon, obs, g, tracking = env.times, env.horizon, env.obs, env.g, env.tracking
    nx = X.shape[1]
    nc = nx - nv
    value, rate, accel, out = env.scratch.value, env.scratch.rate, env.scratch.accel, env.scratch.errors
    n_regions = regions.shape[1]
    for i in range(X.shape[0]):
        x = X[i]
        t = times[i]
        row = obs[i]
        for j in range(nx):
            row[j] = x[j]
        sample_curve(references[i], t, value, rate, accel)
        at = _write_point(row, nx, value, rate, curve_sizes(references[i]), nc, nv)
        system.errors(x, value, rate, accel, p, out)
        row[at] = out[0]
        at += 1
        ev_sq = 0.0
        for j in range(nv):
            row[at] = out[1 + j]  # e_q
            row[at + nv] = out[1 + nv + j]  # e_v
            ev_sq += out[1 + nv + j] * out[1 + nv + j]
            at += 1
        at += nv
        tracking[i, 0] = out[0]
        tracking[i, 1] = ev_sq
        for k in range(n_regions):
            region = regions[i, k]
            if region[REGION_ACTIVE] == 0.0:
                g[i, k] = np.inf
                row[at : at + nc + nv + 5] = 0.0
                at += nc + nv + 5
                continue
            g_k = _constraint(system, x, region, t, p, value, rate, accel, True)  # leaves c(t), ċ(t) in value, rate
            b, b_rate, _ = region_radius(region, t)
            g[i, k] = g_k
            at = _write_point(row, at, value, rate, curve_sizes(region), nc, nv)
            row[at], row[at + 1], row[at + 2], row[at + 3], row[at + 4] = b, b_rate, region[REGION_SIGN], 1.0, g_k
            at += 5
        row[at] = t / horizon[i]


@jit(borrows=True)
def rewards(tracking, A, weights, period, out):
    """The reward of every env: ``−(w_Ψ Ψ + w_v |e_v|² + w_a |a|²) Δ`` with (Ψ, |e_v|²) from
    :func:`observe` and the action A[i] in [−1, 1]^m."""
    for i in range(A.shape[0]):
        a_sq = 0.0
        for j in range(A.shape[1]):
            a_sq += A[i, j] * A[i, j]
        out[i] = -(weights[0] * tracking[i, 0] + weights[1] * tracking[i, 1] + weights[2] * a_sq) * period


@jit(borrows=True, separate=True)
def step(system, env, period, minimum):
    """A whole env step for every env (:class:`EnvArrays`): :func:`advance`, then :func:`conclude`."""
    advance(system, env, period, minimum)
    conclude(system, env, period)


@jit(borrows=True)
def conclude(system, env, period):
    """What follows :func:`advance` in a step: :func:`observe` at the new times and
    :func:`rewards` (an env that did not step is observed at its old time)."""
    for i in range(env.X.shape[0]):
        env.times[i] = (env.steps[i] + (1 if env.stepping[i] and env.status[i] == STEP_OK else 0)) * period
    observe(system, env)
    rewards(env.tracking, env.A, env.weights, period, env.reward)


# ----------------------------------------------------------------------------- Python binding
def read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array``.  Kernels receive the arrays they only read (region and
    reference rows, the shield's inputs) as such views, so that a kernel reading them has one
    compiled type whether the rows come from an env's own arrays or from another's read-only
    view (numba types writable and read-only arrays apart)."""
    view = array.view()
    view.setflags(write=False)
    return view


def _struct_of(values):
    """A :class:`Bundle` of the NamedTuple ``values``, in compiled code only (:func:`pack`)."""
    raise TypeError("_struct_of runs in compiled code only; use kernels.pack")


@numba.extending.overload(_struct_of)
def _struct_of_overload(values):
    if not isinstance(values, numba.types.BaseNamedTuple):
        return None
    struct_type = BundleType(list(zip(values.fields, values.types)))
    # numba sets a struct's fields by attribute only, so the constructor of these field names
    # is written out (as numba's own ``structref.define_constructor`` does).
    source = "def construct(values):\n    struct = new(struct_type)\n"
    source += "".join(f"    struct.{name} = values.{name}\n" for name in values.fields)
    source += "    return struct\n"
    scope = {"new": numba.experimental.structref.new, "struct_type": struct_type}
    exec(source, scope)
    return scope["construct"]


@jit
def _pack(values):
    return _struct_of(values)


def pack(values: tuple):
    """The NamedTuple ``values`` as one :class:`Bundle` for the kernels.  numba unboxes every
    array argument of a call from Python (about 100 ns each: 3 µs for the shield's thirty
    arrays); a bundle is one reference (about 0.3 µs), so a kernel called once per env step
    takes its arrays as one.  With ``NUMBA_DISABLE_JIT=1`` the NamedTuple itself."""
    if not (isinstance(values, tuple) and hasattr(type(values), "_fields")):
        raise TypeError(f"kernels.pack takes a NamedTuple of arrays and numbers, got {type(values).__name__}")
    if numba.config.DISABLE_JIT:
        return values
    return _pack(values)


def bind(kernel, token: SystemToken, example: tuple):
    """``kernel`` with its leading ``system`` argument fixed to ``token``, compiled (or loaded from
    the cache) for the types of ``example`` (the remaining arguments), as a fast callable: its
    native entry point, without numba's per-call typing of the arguments (module docstring).
    With ``NUMBA_DISABLE_JIT=1`` the plain Python function is bound instead."""
    if not isinstance(kernel, numba.core.registry.CPUDispatcher):
        return functools.partial(kernel, token)
    signature = (token.numba_type, *(numba.typeof(argument) for argument in example))
    kernel.compile(signature)
    return functools.partial(kernel.overloads[signature].entry_point, token)
