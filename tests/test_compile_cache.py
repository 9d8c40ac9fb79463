"""The kernel cache (``geocbf_gym/systems/compilation.py``): keyed by the code, never failing,
and saying when it compiles.

* A second process loads every generic kernel from the cache and writes nothing (the suite's
  one cold compile of a system: marked slow).
* The cache key follows the code: in a copy of the package, an edit to a helper in another file
  than the system's (the attitude kernels the pendulum calls) is compiled, not loaded stale; a
  docstring edit recompiles nothing; closure constants of a factory-made kernel are in the key.
* No writable cache folder: the kernels compile in memory with one warning.  A package folder
  that cannot be written: the user's cache folder is used.  A damaged entry: recompiled, with a
  warning naming the file; an index naming a type this code lacks (another version's): stale,
  replaced without a warning.
"""

import json
import os
import pickle
import shutil
import subprocess
import sys
import weakref
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.systems import compilation, kernels

PACKAGE = Path(geocbf_gym.__file__).resolve().parent


def _python(code: str, env: dict, cwd: Path) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter with ``env`` added to this one's environment; its shields
    start no helper process (``compilation.compile_beside``) unless ``env`` says so."""
    environment = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PYTHONPATH")}
    environment.update({compilation.HELPER_VARIABLE: "0"} | env)
    return subprocess.run([sys.executable, "-c", code], env=environment, cwd=cwd, capture_output=True, text=True)


def _copy_package(tmp_path: Path, block_in_tree_cache: bool = False) -> Path:
    """A copy of the package under ``tmp_path/site``; with ``block_in_tree_cache`` a file named
    ``__pycache__`` in every folder, so no cache can be written beside the sources (as in a
    read-only install: the tests run as root, whom file modes do not stop)."""
    site = tmp_path / "site"
    shutil.copytree(PACKAGE, site / "geocbf_gym", ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    if block_in_tree_cache:
        for folder in [site / "geocbf_gym", *(site / "geocbf_gym").rglob("*")]:
            if folder.is_dir():
                (folder / "__pycache__").write_text("not a folder")
    return site


# ----------------------------------------------------------------------------- the key
PSI = """
import json, numpy as np
from geocbf_gym.geometry import so3
from geocbf_gym.systems import RigidBodyPendulum
from geocbf_gym.systems.kernels import SystemToken
import geocbf_gym.systems.base as base
system = RigidBodyPendulum()
value = system.psi(so3.exp(np.array([0.3, -0.2, 0.4])), np.eye(3))
kernel = base._psi_rows
print(json.dumps({"psi": float(value), "misses": sum(kernel.stats.cache_misses.values()),
                  "hits": sum(kernel.stats.cache_hits.values()), "key": system.token().key}))
"""


def test_an_edit_to_a_helper_in_another_file_is_compiled_and_a_docstring_edit_is_not(tmp_path):
    site = _copy_package(tmp_path)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(site)}

    def run() -> dict:
        result = _python(PSI, env, site)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout.strip().splitlines()[-1])

    first = run()
    assert first["misses"] == 1 and first["hits"] == 0
    again = run()
    assert again == {**first, "misses": 0, "hits": 1}  # loaded, same answer

    # The pendulum's Ψ is in rigid_body.py (attitude_psi), not in pendulum3d.py: doubling it
    # there must reach the compiled generic kernel of the pendulum.
    helpers = site / "geocbf_gym" / "systems" / "rigid_body.py"
    source = helpers.read_text()
    start = source.index("def attitude_psi(")
    end = source.index("\n\n\n", start)
    body = source[start:end]
    assert body.count("return ") == 1
    edited = body.replace("return ", "return 2.0 * (", 1) + ")"
    helpers.write_text(source[:start] + edited + source[end:])
    second = run()
    assert second["psi"] == pytest.approx(2.0 * first["psi"], rel=1e-15)
    assert second["misses"] == 1 and second["key"] != first["key"]

    # A docstring (and a comment) edit changes no code: everything loads from the cache.
    source = helpers.read_text()
    edited = source.replace('"""The attitude of a rigid body', '"""Edited.\n\nThe attitude of a rigid body', 1)
    helpers.write_text(edited.replace("# Newton–Schulz projection", "# An added line.\n# Newton–Schulz projection", 1))
    third = run()
    assert third == {**second, "misses": 0, "hits": 1}


def _factory(scale: float):
    @numba.njit
    def psi(x, c, p):
        return scale * x[0]

    return psi


@numba.njit
def _add_one(x):
    return x + 1.0


@numba.njit
def _add_two(x):
    return x + 2.0


def _caller(inner):
    @numba.njit
    def outer(x):
        return inner(x)

    return outer


def test_closure_constants_and_called_kernels_are_in_the_digest():
    digest = compilation.code_digest
    assert digest([_factory(1.0)]) == digest([_factory(1.0)])
    assert digest([_factory(1.0)]) != digest([_factory(2.0)])
    assert digest([_caller(_add_one)]) == digest([_caller(_add_one)])
    assert digest([_caller(_add_one)]) != digest([_caller(_add_two)])


def _write_one(x):
    x[0] = 1.0


def _allocate(n):
    return np.empty(n)


def _calls_allocating(n):
    return _allocating_kernel(n)[0]


_allocating_kernel = compilation.jit(_allocate)


def test_a_borrowing_kernel_is_keyed_apart_and_cannot_allocate():
    # Compiled without reference counting, a kernel's machine code differs, and so does the key
    # of every kernel that calls it.
    digest = compilation.code_digest
    plain, borrowing = compilation.jit(_write_one), compilation.jit(borrows=True)(_write_one)
    assert digest([plain]) != digest([borrowing])
    assert digest([_caller(plain)]) != digest([_caller(borrowing)])
    # numba refuses a borrowing kernel that allocates, or that calls a kernel that does (the
    # callee is compiled without reference counting as well), so no array can leak.
    for function in (_allocate, _calls_allocating):
        with pytest.raises(numba.core.errors.TypingError):
            compilation.jit(borrows=True)(function)(3)
    # The env's step kernels and the shield's borrow, down to their loops: what they take from
    # their packed arrays is borrowed too (``compilation.BundleType``).
    from geocbf_gym.control import safety_filter

    loops = (kernels.rk4_step, kernels.substep_count, kernels.sample_curve, kernels.rewards, kernels.copy_into)
    entries = (kernels.step, kernels.advance, kernels.observe, safety_filter.shield_kernel, safety_filter.shielded_step)
    for kernel in (*loops, *entries):
        assert kernel.targetoptions["_nrt"] is False, kernel


def test_systems_with_the_same_kernels_share_one_token_key_and_others_do_not():
    from geocbf_gym.systems import PointMass, RigidBodyPendulum

    class HeavyPointMass(PointMass):
        pass

    assert HeavyPointMass.token().key == PointMass.token().key
    assert HeavyPointMass.token().key != RigidBodyPendulum.token().key


def test_the_code_that_makes_system_kernels_methods_is_in_every_token_key(monkeypatch):
    # The method overloads and the region-kind dispatch are compiled into every generic kernel,
    # though no kernel names them (``system`` is an argument): an edit to any of them must give
    # every system a new key, or the generic kernels would load stale machine code.
    from geocbf_gym.systems import PointMass

    key = kernels.SystemToken(PointMass.kernels).key
    assert key == PointMass.token().key
    original = kernels._METHOD_CODE
    for i, function in enumerate(original):
        monkeypatch.setattr(kernels, "_METHOD_CODE", (*original[:i], _add, *original[i + 1 :]))
        assert kernels.SystemToken(PointMass.kernels).key != key, function
    # This module's lowering of a call between kernels (by symbol, read-only arguments) shapes
    # every kernel's machine code: it is in every kernel's digest.
    lowering = compilation._compiler_digest()
    monkeypatch.setattr(compilation, "_digests", weakref.WeakKeyDictionary())  # no digest of the edit kept
    monkeypatch.setattr(compilation, "_symbol_call", _add)
    assert compilation._compiler_digest.__wrapped__() != lowering
    before = compilation.code_digest([_add])
    monkeypatch.setattr(compilation, "_compiler_digest", lambda: b"another lowering")
    assert compilation.code_digest([_add]) != before


def test_a_digest_does_not_depend_on_the_process_s_state(monkeypatch):
    # The standard library's code is not hashed: hashing it read its state (the lowering's
    # importlib reaches sys.meta_path, where pytest adds its import hook), so every kernel's key
    # differed between a test run and the processes it starts, and each compiled every kernel again.
    def afresh(digest):
        monkeypatch.setattr(compilation, "_digests", weakref.WeakKeyDictionary())  # nothing remembered
        return digest()

    lowering = afresh(compilation._compiler_digest.__wrapped__)
    kernel = afresh(lambda: compilation.code_digest([kernels.observe]))
    monkeypatch.setattr(sys, "path", ["/somewhere/else", *sys.path])
    monkeypatch.setattr(sys, "meta_path", [_NoFinder(), *sys.meta_path])
    assert afresh(compilation._compiler_digest.__wrapped__) == lowering
    assert afresh(lambda: compilation.code_digest([kernels.observe])) == kernel


class _NoFinder:
    """An import hook that finds nothing (as another process's own hooks would be)."""

    def find_spec(self, *arguments):
        return None


def _reading_dunders(module_doc: str, module_file: str):
    """A function whose code reads ``__doc__`` and ``__file__`` attributes, defined in a module
    with the given docstring and path."""
    scope = {"__name__": "reading_dunders", "__doc__": module_doc, "__file__": module_file}
    exec("def names(f):\n    return f.__doc__, f.__file__\n", scope)
    return scope["names"]


def test_a_module_s_docstring_and_path_are_not_in_its_functions_digests():
    # An attribute ``f.__doc__`` shares its name with the module's global ``__doc__``: that is
    # not something the code reads, so neither a module docstring edit nor another install
    # folder compiles anything again.
    digest = compilation.code_digest
    assert digest([_reading_dunders("one", "/a/module.py")]) == digest([_reading_dunders("two", "/b/module.py")])


def _mutually_recursive(step: int):
    """``even`` and ``odd`` calling each other, ``odd`` stepping by ``step``: fresh functions."""
    scope = {"__name__": "mutually_recursive"}
    source = (
        "def even(n):\n    return True if n == 0 else odd(n - 1)\n"
        f"def odd(n):\n    return False if n == 0 else even(n - {step})\n"
    )
    exec(source, scope)
    return scope["even"], scope["odd"]


def test_recursive_code_has_one_digest_whichever_function_is_hashed_first(tmp_path):
    digest = compilation.code_digest
    even, odd = _mutually_recursive(1)
    first = digest([even]), digest([odd])
    even, odd = _mutually_recursive(1)  # the same code, hashed the other way round
    odd_digest = digest([odd])
    assert (digest([even]), odd_digest) == first
    assert digest([_mutually_recursive(2)[0]]) != first[0]  # an edit to odd is an edit to even
    # A recursive kernel compiles, and a second process loads it from the cache (hashing it
    # recursed without end before).
    modules = tmp_path / "modules"
    modules.mkdir()
    (modules / "recursive_kernel.py").write_text(RECURSIVE)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(modules)}
    runs = [_python(RECURSIVE_RUN, env, tmp_path) for _ in range(2)]
    assert all(run.returncode == 0 for run in runs), [run.stderr for run in runs]
    results = [json.loads(run.stdout.strip().splitlines()[-1]) for run in runs]
    assert results == [{"value": 120, "hits": 0}, {"value": 120, "hits": 1}]


RECURSIVE = """
from geocbf_gym.systems.compilation import jit


@jit
def factorial(n):
    return 1 if n <= 1 else n * factorial(n - 1)
"""

RECURSIVE_RUN = """
import json
import recursive_kernel
value = recursive_kernel.factorial(5)
print(json.dumps({"value": value, "hits": sum(recursive_kernel.factorial.stats.cache_hits.values())}))
"""


# ----------------------------------------------------------------------------- separate kernels
SEPARATE = """
from geocbf_gym.systems.compilation import jit


@jit(separate=True)
def inner(x):
    return 3.0 * x


@jit
def outer(x):
    return inner(x) + 1.0
"""

SEPARATE_RUN = """
import json, numba
import separate_kernels as module
value = module.outer(2.0)
signature = (numba.types.float64,)
linked = module.outer.overloads[signature].library._get_module_for_linking()
print(json.dumps({
    "value": value,
    "defined": [f.name for f in linked.functions if not f.is_declaration],
    "inner": module.inner.overloads[signature].fndesc.mangled_name,
    "outer": [sum(module.outer.stats.cache_misses.values()), sum(module.outer.stats.cache_hits.values())],
    "inner_stats": [sum(module.inner.stats.cache_misses.values()), sum(module.inner.stats.cache_hits.values())],
}))
"""


def test_a_separate_kernel_is_called_not_compiled_into_its_callers_and_its_cache_follows_its_code(tmp_path):
    # A separate kernel's machine code is its own, and its callers call it by a symbol named by
    # its code: they do not hold a copy, so it is compiled once, not again inside each caller.
    modules = tmp_path / "modules"
    modules.mkdir()
    source = modules / "separate_kernels.py"
    source.write_text(SEPARATE)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(modules)}

    def run() -> dict:
        result = _python(SEPARATE_RUN, env, tmp_path)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout.strip().splitlines()[-1])

    first = run()
    assert first["value"] == 7.0
    assert first["outer"] == [1, 0] and first["inner_stats"] == [1, 0]
    assert first["inner"] not in first["defined"] and not any("inner" in name for name in first["defined"])
    # A new process loads the caller, the callee loaded first (its symbol defined before the
    # caller's machine code is linked).
    assert run() | {"defined": None} == first | {"defined": None, "outer": [0, 1], "inner_stats": [0, 1]}
    # The callee's entry gone (a cleaned cache): it is compiled again, and the cached caller
    # calls the new machine code.
    for path in (tmp_path / "cache").rglob("*inner*"):
        path.unlink()
    again = run()
    assert again["value"] == 7.0 and again["outer"] == [0, 1] and again["inner_stats"] == [1, 0]
    # An edit to the callee: the caller's key holds the callee's code, so both compile again.
    source.write_text(SEPARATE.replace("3.0 * x", "4.0 * x"))
    edited = run()
    assert edited["value"] == 9.0 and edited["outer"] == [1, 0] and edited["inner_stats"] == [1, 0]


CHAIN = SEPARATE + "\n\n@jit\ndef top(x):\n    return outer(x) * 2.0\n"

CHAIN_RUN = """
import json, sys
import chain_kernels as module
kernel = getattr(module, sys.argv[1])
print(json.dumps({"value": kernel(2.0), "compiled": [
    k.__name__ for k in (module.inner, module.outer, module.top) if sum(k.stats.cache_misses.values())
]}))
"""


def test_a_caller_compiled_beside_a_cached_kernel_keeps_that_kernel_s_link_to_its_separate_callee(
    tmp_path, monkeypatch
):
    # `outer` calls the separate `inner`.  A process that loads `outer` from the cache and
    # compiles `top` (which calls `outer`) must cache `top` with the link to `inner`: numba
    # restores a loaded kernel's links to its compile result only, so `top` was cached without
    # it and the next process loading `top` crashed (`inner`'s symbol undefined).
    modules = tmp_path / "modules"
    modules.mkdir()
    (modules / "chain_kernels.py").write_text(CHAIN)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(modules)}

    def run(kernel: str) -> tuple[dict, str]:
        result = subprocess.run(
            [sys.executable, "-c", CHAIN_RUN, kernel],
            env={k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PYTHONPATH")} | env,
            cwd=tmp_path,
            capture_output=True,
            text=True,
        )
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout.strip().splitlines()[-1]), result.stderr

    assert run("outer")[0] == {"value": 7.0, "compiled": ["inner", "outer"]}
    assert run("top")[0] == {"value": 14.0, "compiled": ["top"]}
    assert run("top")[0] == {"value": 14.0, "compiled": []}
    # An entry that lacks the link all the same (written by code that lost it): not loaded,
    # since LLVM would abort the process linking it, but compiled again, with a warning.
    (entry,) = (tmp_path / "cache").rglob("*_top.py*.nbc")
    monkeypatch.syspath_prepend(str(modules))  # unpickling the entry imports its module,
    payload = pickle.loads(entry.read_bytes())
    del sys.modules["chain_kernels"]  # not kept for other tests
    assert [link.qualname for link in payload[7]] == ["inner"]  # numba's reload_init
    entry.write_bytes(numba.core.serialize.dumps((*payload[:7], (), *payload[8:])))
    unlinked, stderr = run("top")
    assert unlinked == {"value": 14.0, "compiled": ["top"]}
    assert "CacheWarning" in stderr and "top" in stderr and "compiled again" in stderr
    assert run("top")[0] == {"value": 14.0, "compiled": []}  # the entry written again, with its link


def test_the_library_s_large_kernels_are_separate_and_their_callers_hold_no_copy():
    # The QP solver, the shield's per-state kernels and the env's step parts are compiled once
    # (the solver once for every system) and called; a caller's machine code holds no copy (the
    # solver's screen, solve_instance, is inlined into its callers by design: most QPs end there).
    import gymnasium as gym

    from geocbf_gym.control import qp, safety_filter
    from geocbf_gym.control.qp import exact
    from geocbf_gym.shields import CBFShield

    env = CBFShield(gym.make("geocbf/PointMass3D-v0"))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    plain = gym.make("geocbf/PointMass3D-v0")  # the unshielded step runs kernels.step
    plain.reset(seed=0)
    plain.step(plain.action_space.sample())
    # A QP whose proposal breaks its row: past the screen, the solver proper runs (and is loaded).
    qp.solve(qp.QPProblem(u_proposed=np.ones(3), cbf_a=np.eye(3)[:1], cbf_b=np.array([-5.0]), limit=np.full(3, 2.0)))

    def defined(kernel) -> list[str]:
        """The functions the machine code of the kernel's first signature in this process defines."""
        result = next(iter(kernel.overloads.values()))
        return [f.name for f in result.library._get_module_for_linking().functions if not f.is_declaration]

    for caller, callees in (
        (safety_filter.shielded_step, ("_rows", "_solve_instance", "_verify_holds", "advance", "observe")),
        (kernels.step, ("advance", "observe")),
        (safety_filter._solve, ("_solve_instance", "_min_norm_point", "_least_violation")),
        (exact._solve_instance, ("_min_norm_point", "_least_violation")),
    ):
        names = defined(caller)
        assert names and not [n for n in names for callee in callees if callee in n], (caller, names)
    for kernel in (
        exact._solve_instance,
        safety_filter._verify_holds,
        exact._least_violation,
        exact._min_norm_point,
        safety_filter._rows,
        safety_filter._solve,
        kernels.advance,
        kernels.observe,
        kernels.step,
    ):
        assert kernel.separate, kernel
    # The shield (writable rows, read-only bounds) and qp.solve (the other way round) share one
    # compiled solver: its inputs are typed read-only whoever calls it (jit's reads).
    qp.solve(qp.QPProblem(u_proposed=np.ones(3), cbf_a=np.eye(3)[:1], cbf_b=np.array([-5.0]), limit=np.full(3, 2.0)))
    assert len(exact._solve_instance.overloads) == 1, list(exact._solve_instance.overloads)
    # Called by symbol or compiled into each caller is part of the machine code: in the key.
    digest = compilation.code_digest
    assert digest([compilation.jit(separate=True)(_add)]) != digest([compilation.jit(_add)])
    assert digest([_caller(compilation.jit(separate=True)(_add))]) != digest([_caller(compilation.jit(_add))])
    assert digest([_caller(compilation.jit(reads=(0,))(_add))]) != digest([_caller(compilation.jit(_add))])
    # So is being inlined into each caller by LLVM (always_inline), which the key missed.
    assert digest([_caller(compilation.jit(always_inline=True)(_add))]) != digest([_caller(compilation.jit(_add))])


def _add(x):
    return x + 1.0


# ----------------------------------------------------------------------------- a helper process
HELPED = """
from geocbf_gym.systems.compilation import jit


@jit(separate=True)
def big(x):
    return 3.0 * x


@jit
def small(x):
    return x + 1.0


def compile_all():
    big(1.0)
    small(1.0)


def fails():
    raise RuntimeError("this helper fails")
"""

CALLER = """
from geocbf_gym.systems.compilation import jit
from helped import kernels


@jit
def use(x):
    return kernels.big(x) + kernels.small(x)
"""

HELPED_RUN = """
import json, sys
from geocbf_gym.systems import compilation
from helped import kernels
import caller
started = compilation.compile_beside(sys.argv[1], kernels.big)
again = compilation.compile_beside(sys.argv[1], kernels.big)
helper = compilation._helpers.get("helped")
value = caller.use(2.0)
print(json.dumps({
    "started": started, "again": again, "value": value, "waited": helper is not None and helper.returncode is not None,
    "helper_rc": None if helper is None else helper.returncode,
    "big": [sum(kernels.big.stats.cache_hits.values()), sum(kernels.big.stats.cache_misses.values())],
}))
"""


def test_a_helper_process_compiles_a_package_s_large_kernels_and_this_process_loads_them(tmp_path, monkeypatch):
    # compile_beside: a second process compiles the package's kernels into the cache while this
    # one goes on; this one's first call of a large (separate) kernel of the package waits for
    # it and loads what it wrote.  A failed helper costs nothing but the wait: the kernel is
    # compiled here.  Nothing is started where the entry exists, twice, or with the variable "0".
    modules = tmp_path / "modules"
    (modules / "helped").mkdir(parents=True)
    (modules / "helped" / "__init__.py").write_text("")
    (modules / "helped" / "kernels.py").write_text(HELPED)
    (modules / "caller.py").write_text(CALLER)

    def run(entry: str, cache: str, **extra) -> dict:
        env = {"NUMBA_CACHE_DIR": str(tmp_path / cache), "PYTHONPATH": str(modules), **extra}
        code = HELPED_RUN.replace("sys.argv[1]", repr(entry))
        result = _python(code, {compilation.HELPER_VARIABLE: "1"} | env, tmp_path)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout.strip().splitlines()[-1]) | {"stderr": result.stderr}

    helped = run("helped.kernels:compile_all", "cache")
    assert helped["started"] and not helped["again"] and helped["value"] == 9.0
    assert helped["waited"] and helped["helper_rc"] == 0
    assert helped["big"] == [1, 0]  # loaded from the helper's entry, not compiled here
    assert "helped's kernels in a helper process" in helped["stderr"]
    monkeypatch.syspath_prepend(str(modules))  # the entries' types, to read them
    assert _entries_missing_a_link(tmp_path / "cache") == []
    filled = run("helped.kernels:compile_all", "cache")
    assert not filled["started"] and filled["big"] == [1, 0] and "helper" not in filled["stderr"]
    off = run("helped.kernels:compile_all", "cache-off", **{compilation.HELPER_VARIABLE: "0"})
    assert not off["started"] and off["big"] == [0, 1] and off["value"] == 9.0
    failed = run("helped.kernels:fails", "cache-failed")
    assert failed["started"] and failed["waited"] and failed["helper_rc"] != 0
    assert failed["big"] == [0, 1] and failed["value"] == 9.0  # compiled here after all


# ----------------------------------------------------------------------------- no cache, damaged cache
SMALL = """
import json, warnings
warnings.simplefilter("always")
with warnings.catch_warnings(record=True) as caught:
    import geocbf_gym.shields
    from geocbf_gym.systems import compilation, kernels
    size = kernels.errors_size(3, 3)
print(json.dumps({"size": size, "folder": compilation.cache_directory(),
                  "warnings": [str(w.message) for w in caught if issubclass(w.category, compilation.CacheWarning)],
                  "hits": sum(kernels.errors_size.stats.cache_hits.values())}))
"""


def test_no_writable_cache_folder_compiles_in_memory_with_one_warning(tmp_path):
    site = _copy_package(tmp_path, block_in_tree_cache=True)
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    env = {
        "PYTHONPATH": str(site),
        "NUMBA_CACHE_DIR": str(blocked / "numba"),
        "XDG_CACHE_HOME": str(blocked / "cache"),
        "HOME": str(blocked),
    }
    result = _python(SMALL, env, tmp_path)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["size"] == 16 and report["folder"] is None
    assert len(report["warnings"]) == 1 and "no writable folder for the numba cache" in report["warnings"][0]


def test_a_package_folder_that_cannot_be_written_uses_the_user_cache_folder(tmp_path):
    site = _copy_package(tmp_path, block_in_tree_cache=True)
    env = {"PYTHONPATH": str(site), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    result = _python(SMALL, env, tmp_path)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["warnings"] == [] and report["folder"].startswith(str(tmp_path / "xdg"))
    assert list((tmp_path / "xdg").rglob("*errors_size*.nbi"))
    # The first compile says so, once, naming the cache folder.
    lines = [line for line in result.stderr.splitlines() if line.startswith("geocbf_gym: compiling")]
    assert len(lines) == 1 and str(tmp_path / "xdg") in lines[0]
    second = json.loads(_python(SMALL, env, tmp_path).stdout.strip().splitlines()[-1])
    assert second["hits"] == 1


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])


DAMAGE = {
    "truncated index": ("nbi", _truncate),
    "empty index": ("nbi", lambda path: path.write_bytes(b"")),
    "truncated data": ("nbc", _truncate),
    "garbage data": ("nbc", lambda path: path.write_bytes(b"\x80\x05garbage" * 10)),
}


# One damage of each file kind by default (each case starts two fresh processes, 5 s); the
# other two in the slow checks.
@pytest.mark.parametrize(
    "damage",
    [
        damage if damage in ("truncated index", "garbage data") else pytest.param(damage, marks=pytest.mark.slow)
        for damage in DAMAGE
    ],
)
def test_a_damaged_cache_entry_is_compiled_again_with_a_warning_naming_it(tmp_path, damage):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    first = _python(SMALL, env, tmp_path)
    assert first.returncode == 0, first.stderr
    suffix, spoil = DAMAGE[damage]
    (entry,) = (tmp_path / "cache").rglob(f"*errors_size*.{suffix}")
    spoil(entry)
    second = _python(SMALL, env, tmp_path)
    assert second.returncode == 0, second.stderr
    report = json.loads(second.stdout.strip().splitlines()[-1])
    assert report["size"] == 16 and report["hits"] == 0
    assert len(report["warnings"]) == 1 and "damaged" in report["warnings"][0]
    assert "errors_size" in report["warnings"][0]
    # The entry was written again: the next process loads it without a word.
    third = json.loads(_python(SMALL, env, tmp_path).stdout.strip().splitlines()[-1])
    assert third["hits"] == 1 and third["warnings"] == []


COPIES = """
import json
import numpy as np
from geocbf_gym.systems import kernels
floats, flags = np.zeros(3), np.zeros(3, dtype=bool)
kernels.copy_into(np.array([1.0, 2.0, 3.0]), floats)
kernels.copy_into(np.array([True, False, True]), flags)
print(json.dumps({"floats": floats.tolist(), "flags": flags.tolist(),
                  "hits": sum(kernels.copy_into.stats.cache_hits.values())}))
"""


def test_an_index_naming_another_signatures_code_is_compiled_again_not_run(tmp_path):
    # An index that maps the float version to the data file of the bool version (edited, or left
    # by numba's numbered data files, which two processes could reuse).  Running that would be wrong.
    import pickle

    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    first = _python(COPIES, env, tmp_path)
    assert first.returncode == 0, first.stderr
    (index,) = (tmp_path / "cache").rglob("*copy_into*.nbi")
    with open(index, "rb") as f:
        version = pickle.load(f)
        stamp, overloads = pickle.loads(f.read())
    assert len(overloads) == 2
    keys = list(overloads)
    overloads[keys[0]], overloads[keys[1]] = overloads[keys[1]], overloads[keys[0]]
    with open(index, "wb") as f:
        pickle.dump(version, f, protocol=-1)
        f.write(pickle.dumps((stamp, overloads), protocol=-1))
    second = _python(COPIES, env, tmp_path)
    assert second.returncode == 0, second.stderr
    report = json.loads(second.stdout.strip().splitlines()[-1])
    assert report["floats"] == [1.0, 2.0, 3.0] and report["flags"] == [True, False, True]
    assert report["hits"] == 0  # both compiled again


def test_an_entry_s_data_file_is_written_before_the_index_names_it_and_other_code_s_files_go(tmp_path, monkeypatch):
    # numba writes the index first and numbers the data files: between its two writes a reader
    # could load the file of that number, which another version of the code sharing the folder
    # may have written for the same signature.  Here the data file comes first, named by the
    # code's stamp and the entry's key, and data files of other stamps are removed.
    cache_file = compilation._CodeStampedFile(str(tmp_path), "copy_into.py311", kernels.copy_into)
    stale = [tmp_path / "copy_into.py311.1.nbc", tmp_path / "copy_into.py311.0123456789abcdef0123-00.nbc"]
    another_kernel = tmp_path / "copy_into_rows.py311.1.nbc"
    for path in (*stale, another_kernel):
        path.write_bytes(b"old")
    save_index = cache_file._save_index

    def checked_save_index(overloads):
        assert all((tmp_path / name).exists() for name in overloads.values())  # written already
        save_index(overloads)

    monkeypatch.setattr(cache_file, "_save_index", checked_save_index)
    cache_file.save(("float64",), b"machine code")
    cache_file.save(("bool",), b"other machine code")
    assert cache_file.load(("float64",)) == b"machine code"
    assert cache_file.load(("bool",)) == b"other machine code"
    assert not any(path.exists() for path in stale) and another_kernel.exists()
    names = sorted(path.name for path in tmp_path.glob("copy_into.py311.*.nbc"))
    stamp = cache_file._source_stamp
    assert len(names) == 2 and all(name.startswith(f"copy_into.py311.{stamp}-") for name in names)


class _Elsewhere:
    """A type of this module, renamed in a pickle to one no module defines (another version's)."""


def test_an_index_naming_a_type_this_code_lacks_is_stale_not_damaged(tmp_path):
    # Another version of the library saved a signature holding a type this version does not
    # define (the QP's work arrays, say): unpickling its index fails.  That index is stale (its
    # stamp is another code's digest), so it reads as empty and the next save replaces it,
    # with no "damaged" warning.
    import pickle
    import warnings

    cache_file = compilation._CodeStampedFile(str(tmp_path), "copy_into.py311", kernels.copy_into)
    key = (("an", "other", "signature"), _Elsewhere())
    data = pickle.dumps(("another code's digest", {key: "copy_into.py311.1.nbc"}), protocol=-1)
    assert data.count(b"_Elsewhere") == 1
    with open(cache_file._index_path, "wb") as f:
        pickle.dump(cache_file._version, f, protocol=-1)
        f.write(data.replace(b"_Elsewhere", b"_Vanished_"))  # same length: still a valid pickle
    with pytest.raises(AttributeError, match="_Vanished_"):
        with open(cache_file._index_path, "rb") as f:
            pickle.load(f)
            pickle.loads(f.read())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cache_file._load_index() == {}
        cache_file.save(("float64",), b"machine code")
        assert cache_file.load(("float64",)) == b"machine code"


# ----------------------------------------------------------------------------- a new process
SHIELDED_STEPS = """
import json
import gymnasium as gym
import numpy as np
import geocbf_gym
from geocbf_gym.control import safety_filter
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.systems import kernels

plain = gym.make("geocbf/PointMass3D-v0")
plain.reset(seed=0)
plain.step(np.full(3, 0.5))
env = CBFShield(gym.make("geocbf/PointMass3D-v0"))
env.reset(seed=0)
env.step(np.full(3, 0.5))
env.shield(np.full(3, 0.5))
envs = VectorCBFShield(gym.make_vec("geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point"))
envs.reset(seed=0)
envs.step(np.full((2, 3), 0.5))
stats = {}
generic = (
    ("step", kernels.step),
    ("observe", kernels.observe),
    ("rewards", kernels.rewards),
    ("shield", safety_filter.shield_kernel),
    ("shielded step", safety_filter.shielded_step),
)
for name, kernel in generic:
    stats[name] = [sum(kernel.stats.cache_hits.values()), sum(kernel.stats.cache_misses.values())]
from geocbf_gym.control.qp import exact

solver = exact._solve_instance  # the solver past its screen: compiled by the helper process on an empty cache
stats["solver"] = [sum(solver.stats.cache_hits.values()), sum(solver.stats.cache_misses.values())]
print(json.dumps(stats))
"""


@pytest.mark.slow
def test_a_second_process_loads_every_generic_kernel_from_the_cache(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path), compilation.HELPER_VARIABLE: "1"}
    first = _python(SHIELDED_STEPS, env, tmp_path)
    assert first.returncode == 0, first.stderr
    compiled = json.loads(first.stdout.strip().splitlines()[-1])
    # The QP solver was compiled beside this process, by the helper process the shield started
    # (compilation.compile_beside), and loaded from its entries; the rest was compiled here.
    assert compiled.pop("solver") == [1, 0] and "in a helper process beside this one" in first.stderr
    assert all(misses >= 1 for _, misses in compiled.values()), compiled  # compiled (and cached) once
    files = sorted(p.name for p in tmp_path.rglob("*.nbc"))
    second = _python(SHIELDED_STEPS, env, tmp_path)
    assert second.returncode == 0, second.stderr
    loaded = json.loads(second.stdout.strip().splitlines()[-1])
    assert all(hits >= 1 and misses == 0 for hits, misses in loaded.values()), loaded
    assert "helper process" not in second.stderr
    assert sorted(p.name for p in tmp_path.rglob("*.nbc")) == files  # nothing new written
    assert "geocbf_gym: compiling" in first.stderr and "geocbf_gym: compiling" not in second.stderr
    assert _entries_missing_a_link(tmp_path) == []


def _entries_missing_a_link(cache: Path) -> list[str]:
    """The cache entries under ``cache`` whose machine code calls a separate kernel (by its
    symbol) that the entry's links (numba's ``reload_init``) do not compile first: loading one
    in a process that has not compiled that kernel would crash it (or, since the check at
    loading, compile it again)."""
    missing = []
    for entry in sorted(cache.rglob("*.nbc")):
        payload = pickle.loads(entry.read_bytes())
        called = {symbol.decode() for symbol in compilation._SYMBOL.findall(payload[0][2][0])}
        linked = {link.symbol for link in payload[7] if isinstance(link, compilation._SymbolLink)}
        if called - linked:
            missing.append(entry.name)
    return missing


def test_a_token_runs_its_systems_kernels_from_python_as_well():
    # What generic kernels call as methods in compiled code, plain Python calls on the token
    # (the path NUMBA_DISABLE_JIT=1 takes).
    from geocbf_gym.systems import PointMass

    x, p = np.array([1.0, 2.0, 3.0, 0.5, 0.0, 0.0]), PointMass().parameters
    token = PointMass.token()
    assert token.psi(x, np.zeros(3), p) == token.region_psi(0, x, np.zeros(3), p) == 14.0
    assert set(kernels.SYSTEM_KERNELS) <= set(vars(token))


# ----------------------------------------------------------------------------- bundles
class _Pair(NamedTuple):
    source: np.ndarray
    target: np.ndarray
    scale: float


def _scale_copy(pair):
    for j in range(pair.source.shape[0]):
        pair.target[j] = pair.scale * pair.source[j]


@pytest.mark.parametrize("borrows", [False, True], ids=["counting", "borrowing"])
def test_a_packed_bundle_gives_kernels_the_arrays_themselves_not_copies(monkeypatch, borrows):
    # This test's NamedTuple lives under tests/: kept out of the shared cache, whose `_pack` index
    # a process that cannot import `tests` would otherwise find unreadable.
    monkeypatch.setattr(kernels._pack, "_cache", numba.core.caching.NullCache())
    scaled_copy = compilation.jit(borrows=borrows)(_scale_copy)
    scaled_copy._cache = numba.core.caching.NullCache()
    source, target = np.arange(4.0), np.zeros(4)
    references = sys.getrefcount(source), sys.getrefcount(target)
    bundle = kernels.pack(_Pair(kernels.read_only(source), target, 2.0))
    assert isinstance(bundle, kernels.Bundle)
    scaled_copy(bundle)
    np.testing.assert_array_equal(target, 2.0 * source)
    source[:] = -1.0  # the bundle holds references: later writes are seen by the kernel
    for _ in range(100):
        scaled_copy(bundle)
    np.testing.assert_array_equal(target, [-2.0] * 4)
    assert bundle._meminfo.refcount == 1  # no call kept a reference to the bundle
    del bundle  # its arrays are released with it (a reference leaked per call would keep them)
    assert (sys.getrefcount(source), sys.getrefcount(target)) == references
    with pytest.raises(TypeError, match="NamedTuple"):
        kernels.pack((source, target))


USER = """
import gymnasium as gym
import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield
for env_id in ("geocbf/PointMass3D-v0", "geocbf/FreeFlyer-v0"):
    for scenario in geocbf_gym.scenario_names(env_id):
        for env in (gym.make(env_id, scenario=scenario), CBFShield(gym.make(env_id, scenario=scenario))):
            env.reset(seed=1)
            env.step(env.action_space.sample())
        vector = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", scenario=scenario)
        envs = VectorCBFShield(vector)
        envs.reset(seed=1)
        envs.step(envs.action_space.sample())
"""


@pytest.mark.slow
def test_geocbf_compile_fills_the_cache_in_worker_processes(tmp_path):
    # The envs are compiled on an empty cache in spawned worker processes, each env reported once
    # its unshielded and shielded parts are ready; the parent names the cache folder.  Then a
    # user's process compiles nothing: every named scenario, single and vector, with and
    # without the shield (a random scenario's draw needed kernels `compile` did not reach).
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    arguments = ["compile", "--workers", "2", "--env", "geocbf/PointMass3D-v0", "--env", "geocbf/FreeFlyer-v0"]
    command = f"from geocbf_gym.train.cli import main; main({arguments!r})"
    result = _python(command, env, tmp_path)
    assert result.returncode == 0, result.stderr
    ready = [line for line in result.stdout.splitlines() if "ready in" in line]
    assert sorted(line.split(":")[0] for line in ready) == ["geocbf/FreeFlyer-v0", "geocbf/PointMass3D-v0"], ready
    assert result.stdout.splitlines()[-1].startswith(f"kernel cache: {tmp_path / 'cache'}")
    user = _python(USER, env, tmp_path)
    assert user.returncode == 0, user.stderr
    assert "geocbf_gym: compiling" not in user.stderr, user.stderr
    # Workers loaded kernels that others compiled and compiled their callers: each caller's
    # entry still compiles every separate kernel it calls before it is loaded.
    assert _entries_missing_a_link(tmp_path / "cache") == []
    assert all(line.endswith("(in worker processes)") for line in ready), ready
    assert result.stdout.splitlines()[-1].startswith("kernel cache: ")
