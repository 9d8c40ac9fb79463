"""How the library's kernels are compiled and cached (docs: the start-up guide).

Every kernel of the library is made with :func:`jit`: numba's ``njit`` without fast-math (IEEE
semantics, so NaN checks work and results do not depend on the machine's vector width), with
an on-disk cache that differs from numba's ``cache=True`` in four ways:

* **Its entries are valid for the code, not for a file's time.**  numba stamps a cache entry
  with the modification time of the one file that defines the kernel, so an edit to a helper
  in another file (the attitude kernels that the pendulum's and the free flyer's kernels call)
  would load stale machine code, and a touched file recompiles.  Here every entry is stamped
  with :func:`code_digest` of its kernel: the kernel's code and that of every kernel it calls,
  in any file, recursively, with the constants they read.  An edit to any code a kernel
  contains recompiles it; a docstring, a comment or a moved line recompiles nothing.  A generic
  kernel compiled for a system is further keyed by the system's token, whose key is the
  digest of the system's own kernels and of the code that makes them methods
  (``kernels.SystemToken``); this module's lowering of calls between kernels is in every
  digest (:func:`_compiler_digest`), and recursion is hashed by name (:func:`_function_digest`).
* **It never fails, and never loads the wrong code.**  Where no cache folder can be written
  (numba tries ``NUMBA_CACHE_DIR``, then ``__pycache__`` beside the sources, then the user's
  cache folder, e.g. ``~/.cache/numba``), the kernels are compiled in memory for the process, with one
  :class:`CacheWarning`.  A damaged cache entry (a truncated, empty or garbage file) is
  removed and compiled again, with a warning naming the file; an index that names a type this
  process cannot import (written by another version of the library) is stale, not damaged, and
  is replaced without a word.  An entry whose code was compiled
  for other argument types than its index says (an index edited or damaged: the data files'
  names hold their key) is compiled again, not run.
* **It says when it compiles.**  The first compile of a system's kernels, and of the
  system-independent ones, writes one line (to the ``geocbf_gym`` logger where logging is
  configured, else to standard error): what is compiled, that it happens once, and where the
  cache lives.  ``geocbf compile`` fills the cache ahead of time.
* **It compiles on two cores at once.**  numba compiles in one thread per process.  On an empty
  cache the first shield of a process starts a helper process that compiles the QP solver
  (the same for every system) while this one compiles the system's kernels; this process's
  first call of the solver waits for the helper and loads what it wrote
  (:func:`compile_beside`).
* **Its file names do not hold a line number** (numba's do), so a moved kernel keeps its entry,
  and a data file's name holds the code's stamp: it is written before the index names it, so
  no process can load another version's machine code from it (numba numbers the data files
  and writes the index first).

**Large kernels are compiled once, and called** (``jit(separate=True)``).  numba compiles a
call from one kernel to another by linking the callee's whole module into the caller's, where
LLVM optimises it and emits its machine code again: the QP solver was compiled again inside
the shield's per-state kernel, then inside the shielded step, once per system, and the env's
``advance`` and ``observe`` inside ``step`` and the shielded step.  A *separate* kernel's
machine code is published under a symbol named by its code digest and argument types, and its
callers call that symbol: nothing is linked into them.  A caller loaded from the cache
declares the symbol; numba's ``reload_init`` hook compiles (or loads) the callee before the
caller's machine code is linked, so the symbol is defined.  Those links pass to every kernel
that calls the caller, including one compiled in a process that loaded the caller from the
cache (numba keeps a loaded kernel's links on its compile result only, so such a kernel was
cached without them, and a later process loading it crashed).  An entry whose machine code
calls a separate kernel that loading it did not compile is refused and compiled again, with a
warning: LLVM would abort the process linking it.  The callee's digest is in the
caller's, as any callee's is, so an edit to it compiles both again.  The price is a call that
LLVM cannot inline: a few nanoseconds plus the copying of its arguments, every array of the
bundles it is given.  So only kernels that run for a microsecond or more per call are separate
(the QP solver, its two stages, the env's step parts), and the shield's row and QP kernels take
the whole batch, so that their call is paid once per step, not once per state.  Measured on an
empty cache, back to back: the point mass's first shielded step 48.9 → 31.8 s, and in another
pair 59.2 → 42.5 s, of which LLVM's part 30.0 → 15.1 s (the start-up guide has the table).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import logging
import os
import re
import subprocess
import sys
import types
import warnings
import weakref
from typing import NamedTuple

import llvmlite.binding
import llvmlite.ir
import numba
import numba.experimental.structref
import numpy as np
from numba.core import cgutils
from numba.core.caching import CompileResultCacheImpl, FunctionCache, IndexDataCacheFile, NullCache
from numba.core.imputils import impl_ret_borrowed, impl_ret_new_ref
from numba.core.registry import CPUDispatcher
from numba.core.runtime.nrtdynmod import _meminfo_struct_type

__all__ = [
    "HELPER_VARIABLE",
    "Bundle",
    "BundleType",
    "CacheWarning",
    "cache_directory",
    "code_digest",
    "compile_beside",
    "jit",
]

_log = logging.getLogger("geocbf_gym.compile")


class CacheWarning(UserWarning):
    """The kernel cache cannot be used as it is (no writable folder, or a damaged entry)."""


# The digest of each function (a kernel's covers its callees', module docstring), dropped with
# the function: a function made later may reuse the address of one collected.
_digests: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
# The functions whose digests are being computed, outermost first, and those found on a cycle
# of calls among them (:func:`_function_digest`).
_hashing: list = []
_cyclic: set = set()


# Packages whose code is not hashed: numpy's and numba's versions (and with numba's, llvmlite's)
# are in the digest instead, and the standard library's changes only with Python's version,
# which the cache's file names hold.  Hashing them would also read their state: the lowering's
# ``importlib`` reaches ``sys.meta_path``, where pytest adds its import hook, so a test run and the
# processes it starts had different keys and each compiled every kernel again.
_EXTERNAL = frozenset(sys.stdlib_module_names) | {"numpy", "numba", "llvmlite"}


def _external(module: str) -> bool:
    """Whether ``module`` belongs to numpy, numba, llvmlite or the standard library (module
    comment above: their code is not hashed)."""
    return module.split(".")[0] in _EXTERNAL


def _dunder(name: str) -> bool:
    """Whether ``name`` is a dunder (``__doc__``, ``__file__``): in ``co_names`` an attribute."""
    return name.startswith("__") and name.endswith("__")


def _hash_value(value, digest, names: tuple) -> None:
    """Feed what compiled code can depend on in ``value`` (a global or closure constant of a
    kernel) into ``digest``: the code of kernels (recursively), the value of numbers,
    strings, tuples and arrays (numba freezes those into the machine code), and for a module
    those of its attributes that the kernel names (``kernels.copy_into``, ``kernels.CURVE_ROW``)."""
    function = getattr(value, "py_func", value)  # a kernel's Python function, or a plain one
    if isinstance(function, types.FunctionType) and not _external(function.__module__ or ""):
        digest.update(_function_digest(function))
        # How a kernel is compiled is part of its machine code, and of its callers' (``jit``'s
        # ``borrows``; ``separate``: called by symbol, or compiled into each caller).
        options = getattr(value, "targetoptions", {})
        if options.get("_nrt") is False:
            digest.update(b"borrows")
        if options.get("forceinline"):  # ``always_inline``: inlined into its callers by LLVM
            digest.update(b"always_inline")
        if getattr(value, "separate", False):
            digest.update(b"separate")
        if getattr(value, "reads", ()):
            digest.update(f"reads{value.reads}".encode())
    elif isinstance(value, np.ndarray):
        digest.update(f"{value.dtype.str}{value.shape}".encode() + np.ascontiguousarray(value).tobytes())
    elif isinstance(value, (tuple, list)):
        digest.update(b"(")
        for item in value:
            _hash_value(item, digest, names)
        digest.update(b")")
    elif isinstance(value, (bool, int, float, complex, str, bytes, np.generic, type(None))):
        digest.update(repr(value).encode())
    elif isinstance(value, types.ModuleType):
        digest.update(value.__name__.encode())
        if not _external(value.__name__):
            for name in names:
                if name in value.__dict__ and not _dunder(name):
                    digest.update(name.encode())
                    _hash_value(value.__dict__[name], digest, ())
    else:  # numba and numpy functions, overload stubs: their versions are in the digest
        digest.update(f"{type(value).__qualname__}:{getattr(value, '__qualname__', '')}".encode())


def _hash_code(code: types.CodeType, digest, skip_first_constant: bool) -> None:
    digest.update(code.co_code)
    digest.update(repr(code.co_names).encode())
    for i, constant in enumerate(code.co_consts):
        if isinstance(constant, types.CodeType):
            _hash_code(constant, digest, False)
        elif isinstance(constant, frozenset):  # `x in {...}`: its repr's order varies between processes
            digest.update(repr(sorted(map(repr, constant))).encode())
        elif not (i == 0 and skip_first_constant):  # the docstring
            digest.update(repr(constant).encode())


def _function_digest(function: types.FunctionType) -> bytes:
    """The digest of ``function``'s code and of what it reads (:func:`code_digest`).

    A function that calls back into one being hashed (a recursive kernel, or the code that
    builds the system methods' kind dispatch) stands there for itself by its name, since its
    code is already in the digest being computed.  What such a cycle's functions digest to then
    depends on which of them was entered first, so none of them is remembered: each is hashed
    afresh from its own entry, and two processes agree on every digest."""
    known = _digests.get(function)
    if known is not None:
        return known
    if function in _hashing:
        for member in _hashing[_hashing.index(function) :]:
            _cyclic.add(member)
        return f"recursion into {function.__module__}.{function.__qualname__}".encode()
    digest = hashlib.sha256()
    code = function.__code__
    _hashing.append(function)
    try:
        _hash_code(code, digest, skip_first_constant=function.__doc__ is not None)
        for cell in function.__closure__ or ():
            _hash_value(cell.cell_contents, digest, code.co_names)
        for name in code.co_names:
            # co_names holds attribute names too: ``f.__doc__`` would read the module's
            # docstring (and ``__file__`` its path) as if a global.  No kernel reads a dunder.
            if name in function.__globals__ and not _dunder(name):
                _hash_value(function.__globals__[name], digest, code.co_names)
    finally:
        _hashing.pop()
    result = digest.digest()
    if function not in _cyclic:
        _digests[function] = result
    if not _hashing:  # the outermost call: every cycle found below it is closed
        _cyclic.clear()
    return result


def code_digest(functions) -> str:
    """A digest of the code of ``functions`` (kernels) and of everything their compiled code
    contains: the kernels they call (found through their globals and closures, recursively,
    into any file), and the numbers, strings and arrays they read from globals or closures,
    with numba's and numpy's versions.  Docstrings, comments and line numbers do not enter.
    Two kernels with the same digest compile to the same machine code."""
    digest = hashlib.sha256(f"numba {numba.__version__} numpy {np.__version__}".encode())
    digest.update(_compiler_digest())
    for function in functions:
        _hash_value(function, digest, ())
    return digest.hexdigest()[:20]


@functools.cache
def _compiler_digest() -> bytes:
    """The digest of this module's changes to how numba compiles a call from one kernel to
    another (:class:`_Kernel`, :func:`_symbol_call`), passes and reads a bundle (:class:`BundleType`)
    and loads a kernel that makes such calls (:class:`_LinkedResultCache`): they shape every
    kernel's machine code and what its cache entry holds, as numba's own version does, so they
    are in every kernel's digest."""
    digest = hashlib.sha256()
    changes = (_symbol, _symbol_call, _SymbolLink.__call__, _Kernel.get_call_template, _Kernel.add_overload)
    bundles = (_box_bundle, _unbox_bundle, _bundle_fields, _bundle_getattr, _bundle_setattr)
    for function in (*changes, *bundles, _LinkedResultCache.rebuild):
        _hash_value(function, digest, ())
    return digest.digest()


# ----------------------------------------------------------------------------- the cache
_announced: set[str] = set()
_warned: set[str] = set()


def _say(message: str) -> None:
    """One line to the ``geocbf_gym`` logger where logging is configured, else to stderr."""
    if _log.hasHandlers():
        _log.info(message)
    else:
        print(message, file=sys.stderr, flush=True)


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, CacheWarning, stacklevel=4)


class _CodeStampedFile(IndexDataCacheFile):
    """numba's index and data files of one kernel, stamped with the kernel's code digest (taken
    when first needed: at the first load, every global the kernel names is defined)."""

    def __init__(self, cache_path: str, filename_base: str, kernel) -> None:
        super().__init__(cache_path, filename_base, source_stamp=None)
        self._kernel = kernel

    @property
    def _source_stamp(self) -> str:
        return code_digest([self._kernel])

    @_source_stamp.setter
    def _source_stamp(self, value) -> None:
        pass  # numba's stamp (the file's time) is replaced by the code's digest

    def save(self, key, data) -> None:
        """The save (numba's) of an entry, in the other order: the data file first, named by the code's
        stamp and the entry's key, then the index that names it.  numba writes the index first
        and numbers the data files, so between its two writes a reader could load the file of
        that number, which another version of the code (sharing the cache folder) may have
        written for the same signature: machine code of other code.  Data files of other stamps
        that the index does not name (another version's, whose index is replaced too) are removed."""
        stamp = self._source_stamp
        base = self._index_name.removesuffix(".nbi")
        data_name = f"{base}.{stamp}-{hashlib.sha256(repr(key).encode()).hexdigest()[:16]}.nbc"
        self._save_data(data_name, data)
        overloads = self._load_index()
        overloads[key] = data_name
        self._save_index(overloads)
        named = set(overloads.values())
        for name in os.listdir(self._cache_path):
            current = name.startswith(f"{base}.{stamp}-") or name in named
            if name.startswith(f"{base}.") and name.endswith(".nbc") and not current:
                try:
                    os.remove(os.path.join(self._cache_path, name))
                except OSError:  # removed by another process meanwhile
                    pass

    def _load_index(self) -> dict:
        """The index (numba's) of this kernel's entries, or none when the index names a type this
        process cannot import: other code wrote it (another version of the library, whose
        signatures hold a type this one lacks, or a process whose own types entered a
        signature), so it is stale, as numba treats an index with another stamp, not damaged.
        The next save replaces it."""
        try:
            return super()._load_index()
        except (AttributeError, ImportError):  # pickle: "Can't get attribute ...", "No module named ..."
            return {}


class _UnlinkedEntry(RuntimeError):
    """A cache entry whose machine code calls a separate kernel that loading it did not compile."""


class _LinkedResultCache(CompileResultCacheImpl):
    """numba's loading of a compiled kernel from its cache entry, checked first: every separate
    kernel its machine code calls (``geocbf_gym.<digest>`` symbols) must be defined once the
    entry's ``reload_init`` has run, or LLVM aborts the process while linking it.  Such an entry
    is refused (:class:`_UnlinkedEntry`) and the kernel compiled again."""

    def rebuild(self, target_context, payload):
        libdata, reload_init = payload[0], payload[7]
        for compile_callee in reload_init or ():
            compile_callee()  # numba runs them again below: each then finds its callee compiled
        object_code = libdata[2][0]  # (name, "object", (object code, bitcode for linking))
        for symbol in sorted(set(_SYMBOL.findall(object_code))):
            if not llvmlite.binding.address_of_symbol(symbol.decode()):
                raise _UnlinkedEntry(f"its machine code calls {symbol.decode()}, which loading it did not compile")
        return super().rebuild(target_context, payload)


class _KernelCache(FunctionCache):
    """numba's per-kernel disk cache with the changes of the module docstring."""

    _impl_class = _LinkedResultCache

    def __init__(self, kernel) -> None:
        py_func = kernel.py_func
        super().__init__(py_func)
        name = f"{py_func.__module__}.{py_func.__qualname__}".replace(".", "_").replace("<", "").replace(">", "")
        self._cache_file = _CodeStampedFile(
            self._cache_path, f"{name}.py{sys.version_info.major}{sys.version_info.minor}", kernel
        )

    def load_overload(self, sig, target_context):
        result = self._load(sig, target_context)
        # A large kernel that a helper process compiles is loaded from what it wrote
        # (:func:`compile_beside`); a small one is compiled here rather than waited for.
        large = getattr(self._cache_file._kernel, "separate", False)
        if result is None and large and _wait_for_helper(self._py_func.__module__):
            result = self._load(sig, target_context)
        if result is None:
            self._announce(sig)
        return result

    def _load(self, sig, target_context):
        """The entry for ``sig`` as numba loads it, or None: none, damaged, or for other types."""
        try:
            result = super().load_overload(sig, target_context)
        except _UnlinkedEntry as error:  # written by code that lost a link (the class's docstring)
            _warn_once(
                f"unlinked {self._cache_file._index_path}",
                f"the numba cache entry of {self._py_func.__qualname__} for {sig} is not used ({error}); "
                "it is compiled again",
            )
            result = None
        except Exception as error:  # a damaged entry of any kind: unpickling, truncation, rebuild
            index = self._cache_file._index_path
            _warn_once(
                index,
                f"the numba cache entry {index} (or a data file beside it) is damaged "
                f"({type(error).__name__}: {error}); it is removed and the kernel compiled again",
            )
            try:
                os.remove(index)
            except OSError:
                pass
            result = None
        if result is not None and tuple(result.signature.args) != tuple(sig):
            # An index naming another entry's data file (edited, or written by numba's own
            # numbering, which reused files): never run code compiled for other types.
            result = None
        return result

    def save_overload(self, sig, data) -> None:
        try:
            super().save_overload(sig, data)
        except OSError as error:  # a folder that became unwritable: the compiled kernel still runs
            _warn_once("save", f"could not write the numba cache in {self._cache_path} ({error}); compiled in memory")

    def _announce(self, sig) -> None:
        system = next((t for t in sig if hasattr(t, "system_key")), None)
        key = "" if system is None else system.system_key
        if key in _announced:
            return
        _announced.add(key)
        what = "the system-independent kernels" if system is None else f"the kernels of {system.label}"
        _say(
            f"geocbf_gym: compiling {what} (once: later processes load them from the cache in "
            f"{self._cache_path}; `geocbf compile` does this ahead of time)"
        )


def _cache_for(kernel):
    try:
        return _KernelCache(kernel)
    except RuntimeError as error:  # numba: "cannot cache function ...: no locator available"
        _warn_once(
            "locator",
            "no writable folder for the numba cache (NUMBA_CACHE_DIR, the package's __pycache__ and the "
            f"user cache folder were tried: {error}); the kernels are compiled in memory in every process. "
            "Set NUMBA_CACHE_DIR to a writable folder to keep them.",
        )
        return NullCache()


# A separate kernel's symbol: the prefix and 32 hex digits of its code and types.
_SYMBOL_PREFIX = "geocbf_gym."
_SYMBOL = re.compile(re.escape(_SYMBOL_PREFIX).encode() + rb"[0-9a-f]{32}")


class _SymbolLink(NamedTuple):
    """What a kernel that calls a separate kernel (``jit(separate=True)``) needs before its
    machine code is loaded from the cache: that kernel compiled (or loaded) for ``signature``,
    so that its symbol is defined.  numba runs it before loading the caller (a compile result's
    ``reload_init``)."""

    module: str
    qualname: str
    signature: tuple

    def __call__(self) -> None:
        self.kernel().compile(self.signature)

    def kernel(self):
        """The separate kernel."""
        kernel = importlib.import_module(self.module)
        for name in self.qualname.split("."):
            kernel = getattr(kernel, name)
        return kernel

    @property
    def symbol(self) -> str:
        """The symbol by which callers call the kernel compiled for ``signature``."""
        return _symbol(self.kernel(), self.signature)


def _symbol(kernel, args: tuple) -> str:
    """The symbol of the separate ``kernel`` compiled for the argument types ``args``: named by
    its code and the types, so that callers compiled in any process call the same code."""
    function = kernel.py_func
    key = f"{function.__module__}.{function.__qualname__}:{code_digest([kernel])}:{args}"
    return _SYMBOL_PREFIX + hashlib.sha256(key.encode()).hexdigest()[:32]


def _symbol_call(symbol: str, fndesc, link: _SymbolLink):
    """The lowering (numba's) of a call to the compiled kernel ``fndesc`` by the process-wide
    ``symbol``, with nothing linked into the caller (numba's own lowering of a call links the
    callee's whole module into the caller's, to be optimised and compiled again there)."""

    def call(context, builder, sig, args):
        function_type = context.call_conv.get_function_type(fndesc.restype, fndesc.argtypes)
        function = cgutils.get_or_insert_function(builder.module, function_type, symbol)
        context.call_conv.decorate_function(function, fndesc.args, fndesc.argtypes, noalias=fndesc.noalias)
        context.active_code_library._reload_init.add(link)
        status, value = context.call_conv.call_function(builder, function, fndesc.restype, fndesc.argtypes, args)
        with cgutils.if_unlikely(builder, status.is_error):
            context.call_conv.return_status_propagate(builder, status)
        return impl_ret_new_ref(context, builder, fndesc.restype, value)

    call.signature = fndesc.argtypes
    call.libs = ()
    return call


class _Kernel(CPUDispatcher):
    """numba's dispatcher, with two changes to a call from another kernel: it compiles the kernel
    for the plain types of its arguments, never for the value of a constant one, and with the
    arguments the kernel only reads (``jit``'s ``reads``) read-only.  numba otherwise
    compiles a kernel once per integer constant it is called with (a ``Literal[int]`` type): the
    attitude errors three times in the free flyer, once per set of offsets.  No kernel of the
    library depends on an argument's value at compile time.  With the region-kind dispatch
    made once per system (``kernels._kind_dispatch``): 61–64 → 58 s to the free flyer's first
    shielded step on an empty cache."""

    def get_call_template(self, args, kws):
        """The call template for the given argument types, made plain (the class docstring)."""
        plain = tuple(numba.types.unliteral(arg) for arg in args)
        # The arguments it only reads, typed read-only (``jit``'s ``reads``): numba converts a
        # caller's writable array to them, and one compile serves every caller.
        plain = tuple(
            arg.copy(readonly=True) if j in getattr(self, "reads", ()) and isinstance(arg, numba.types.Array) else arg
            for j, arg in enumerate(plain)
        )
        return super().get_call_template(plain, {name: numba.types.unliteral(t) for name, t in kws.items()})

    def add_overload(self, cres) -> None:
        """numba's, and for a separate kernel (``jit(separate=True)``) its machine code published
        under a symbol named by its code and types, which calls from other kernels reach."""
        # The links to the separate kernels its machine code calls, which a caller compiled later
        # inherits from its library: numba restores them to a loaded kernel's compile result
        # only, so a caller compiled in a process that loaded this kernel from the cache was
        # cached without them, and a later process loading that caller crashed (the callee's
        # symbol undefined).
        cres.library._reload_init.update(cres.reload_init or ())
        super().add_overload(cres)
        if not getattr(self, "separate", False):
            return
        args = tuple(cres.signature.args)
        function = self.py_func
        symbol = _symbol(self, args)
        address = cres.library.get_pointer_to_function(cres.fndesc.mangled_name)
        if not address:
            raise RuntimeError(f"the compiled {function.__qualname__} for {args} has no machine code to call")
        llvmlite.binding.add_symbol(symbol, address)
        call = _symbol_call(symbol, cres.fndesc, _SymbolLink(function.__module__, function.__qualname__, args))
        self.targetctx.remove_user_function(cres.entry_point)
        self.targetctx.insert_func_defn([(call, cres.entry_point, call.signature)])


# ----------------------------------------------------------------------------- bundles
class BundleType(numba.types.StructRef):
    """numba's type of a :class:`Bundle`: the names and types of its fields (those of the
    NamedTuple it was packed from).  A numba ``StructRef`` whose fields a kernel reads without
    numba's reference counting (:func:`_bundle_getattr`)."""

    def preprocess_fields(self, fields):
        """The fields' types as numba holds them (literal types, e.g. of a constant, widened)."""
        return tuple((name, numba.types.unliteral(typ)) for name, typ in fields)


class Bundle(numba.experimental.structref.StructRefProxy):
    """A NamedTuple of arrays and numbers packed by ``kernels.pack`` into one numba struct (a
    ``StructRef`` holding references to the arrays, not copies).  Python keeps the NamedTuple
    to read; kernels take the bundle and read its fields by the same names (``env.X``)."""

    __slots__ = ()


numba.extending.register_model(BundleType)(numba.core.datamodel.models.StructRefModel)


@numba.extending.box(BundleType)
def _box_bundle(typ, value, c):
    """A bundle returned to Python (by ``kernels.pack``): a :class:`Bundle` holding its memory block."""
    meminfo = cgutils.create_struct_proxy(typ)(c.context, c.builder, value=value).meminfo
    boxed_meminfo = c.box(numba.types.MemInfoPointer(numba.types.voidptr), meminfo)
    constructor = c.pyapi.unserialize(c.pyapi.serialize_object(Bundle._numba_box_))
    boxed_type = c.pyapi.unserialize(c.pyapi.serialize_object(typ))
    bundle = c.pyapi.call_function_objargs(constructor, [boxed_type, boxed_meminfo])
    for reference in (constructor, boxed_type, boxed_meminfo):
        c.pyapi.decref(reference)
    return bundle


@numba.extending.unbox(BundleType)
def _unbox_bundle(typ, obj, c):
    """A :class:`Bundle` passed from Python: its memory block, whose reference count numba raises
    (and lowers after the call).  A borrowing kernel's call does not lower it, so the reference
    is given back at once: the Python object keeps the block alive while the kernel runs
    (numba's structref leaked one reference per such call, and with it the bundle's arrays)."""
    info = c.pyapi.object_getattr_string(obj, "_meminfo")
    meminfo = c.unbox(numba.types.MemInfoPointer(numba.types.voidptr), info)
    c.pyapi.decref(info)
    if not c.context.enable_nrt:
        signature = llvmlite.ir.FunctionType(llvmlite.ir.VoidType(), [cgutils.voidptr_t])
        release = cgutils.get_or_insert_function(c.builder.module, signature, "NRT_MemInfo_release")
        with c.builder.if_then(c.builder.not_(meminfo.is_error)):
            c.builder.call(release, [meminfo.value])
    bundle = cgutils.create_struct_proxy(typ)(c.context, c.builder)
    bundle.meminfo = meminfo.value
    return numba.extending.NativeValue(bundle._getvalue(), is_error=meminfo.is_error)


@numba.extending.infer_getattr
class _BundleAttribute(numba.core.typing.templates.AttributeTemplate):
    key = BundleType

    def generic_resolve(self, typ, attr):
        return typ.field_dict.get(attr)


def _bundle_fields(context, builder, typ, value):
    """The fields of the bundle ``value`` (numba's payload struct), reached from its memory
    block's header (NRT_MemInfo, whose fourth member is the data pointer) directly: numba's
    structref asks its runtime for the pointer, which a borrowing kernel does not have."""
    meminfo = cgutils.create_struct_proxy(typ)(context, builder, value=value).meminfo
    header = builder.bitcast(meminfo, _meminfo_struct_type.as_pointer())
    payload = typ.get_data_type()
    data = builder.load(cgutils.gep(builder, header, 0, 3))
    data = builder.bitcast(data, context.get_value_type(payload).as_pointer())
    return cgutils.create_struct_proxy(payload)(context, builder, ref=data)


@numba.core.imputils.lower_getattr_generic(BundleType)
def _bundle_getattr(context, builder, typ, value, attr):
    """A field of a bundle, borrowed: the bundle holds a reference to it for as long as the
    kernel runs.  In a borrowing kernel (``jit(borrows=True)``) no reference is counted; with
    numba's structref one was counted for every array of every field read, an atomic increment
    and decrement each (0.5 µs of a shielded step's call, for its forty arrays)."""
    field = getattr(_bundle_fields(context, builder, typ, value), attr)
    return impl_ret_borrowed(context, builder, typ.field_dict[attr], field)


@numba.core.imputils.lower_setattr_generic(BundleType)
def _bundle_setattr(context, builder, sig, args, attr):
    """A field of a bundle set (by ``kernels.pack`` only, as it builds one): the new value's
    reference counted, the old one's released, as numba's structref does."""
    bundle_type, value_type = sig.args
    bundle, value = args
    fields = _bundle_fields(context, builder, bundle_type, bundle)
    field_type = bundle_type.field_dict[attr]
    value = context.cast(builder, value, value_type, field_type)
    context.nrt.incref(builder, field_type, value)
    context.nrt.decref(builder, field_type, getattr(fields, attr))
    setattr(fields, attr, value)


def jit(
    function=None, *, always_inline: bool = False, borrows: bool = False, separate: bool = False, reads: tuple = ()
):
    """Compile ``function`` as a kernel of the library (module docstring): ``numba.njit`` with
    IEEE semantics and the library's disk cache.  The plain function with ``NUMBA_DISABLE_JIT=1``.
    ``@jit``, ``@jit(always_inline=True)``, ``@jit(borrows=True)``.

    ``borrows``: the kernel only reads and writes arrays it is given (it allocates none and
    calls no kernel that returns a new array; the fields of a bundle it is given are borrowed
    too), so it is compiled without numba's reference counting.  numba otherwise counts a
    reference to every array passed from one kernel to another, an atomic increment and
    decrement around each call: profiled, 58 % of a vector env's step kernel, and the single
    reason a compiled RK4 substep of the point mass took 180 ns where its arithmetic takes 20.
    The env's step kernels and everything they call borrow (``systems/kernels.py``), and so do
    the shield's kernels and the QP solver (its work arrays made once by its caller,
    ``qp.exact.QPWork``); kernels that allocate do not.
    numba refuses to compile a borrowing kernel that allocates, or that calls a kernel that
    allocates (the callee is compiled without reference counting too), so none can leak.

    Kernels are not inlined at numba's IR level (LLVM inlines the small ones): measured on the
    point mass and the free flyer, IR-inlining even the smallest helpers saved no compile time,
    and inlining the curve helpers into the curve sampler cost 13 s more.  ``always_inline``
    asks LLVM (not numba) to inline the kernel into every caller, for the few small kernels that
    run in an env's innermost loop (the curve sampler, per region and substep): measured at
    N = 1024, 10–15 % off a vector env's step for 1 s more compile time.  numba's C-callable twin
    of every kernel (``no_cfunc_wrapper``: used only to pass a kernel as a C function pointer,
    which the library never does) is not built: 45 → 39 s to the point mass's first shielded step
    on an empty cache, 143 → 103 s for all four envs.

    ``separate``: the kernel is compiled once and its callers call it by symbol, not holding a
    copy of its machine code (module docstring); for a kernel at a module's top level whose
    call takes a microsecond or more.

    ``reads``: the positions of the arguments the kernel only reads.  A call from another
    kernel passes them read-only (numba converts a writable array), so callers that hold
    writable arrays and callers that hold read-only views share one compiled kernel (numba
    otherwise types the two apart and compiles the kernel once for each)."""
    if function is None:
        return functools.partial(jit, always_inline=always_inline, borrows=borrows, separate=separate, reads=reads)
    if numba.config.DISABLE_JIT:
        return function
    options = {"nopython": True, "fastmath": False, "no_cfunc_wrapper": True, "forceinline": always_inline}
    if borrows:
        options["_nrt"] = False  # numba's switch for its reference counting (its own tests use it)
    if separate and "<locals>" in function.__qualname__:
        raise ValueError(f"a separate kernel is defined at a module's top level, not {function.__qualname__}")
    dispatcher = _Kernel(function, locals={}, targetoptions=options)
    dispatcher.separate = separate
    dispatcher.reads = tuple(reads)
    dispatcher._cache = _cache_for(dispatcher)
    return dispatcher


def cache_directory() -> str | None:
    """The folder where the library's compiled kernels are cached (None: compiled in memory)."""
    from geocbf_gym.systems import kernels

    cache = getattr(kernels.step, "_cache", None)
    return None if cache is None or isinstance(cache, NullCache) else cache.cache_path


# ----------------------------------------------------------------------------- compiling beside
#: The environment variable that turns the helper processes of :func:`compile_beside` off ("0");
#: the helpers themselves run with it, so that none starts another.
HELPER_VARIABLE = "GEOCBF_COMPILE_HELPER"
# The helper processes this process started and has not waited for, by the package whose
# kernels each compiles; the packages already considered (one helper at most for each).
_helpers: dict[str, subprocess.Popen] = {}
_considered: set[str] = set()
# How long a kernel waits for a helper before compiling itself (a helper compiles in 10-15 s).
_HELPER_SECONDS = 300.0


def compile_beside(entry: str, probe) -> bool:
    """Start a helper process that compiles, into the cache, the kernels of ``probe``'s package
    while this process compiles its own: numba compiles in one thread per process, so on a cold
    cache the QP solver (10-15 s, the same for every system) can be compiled on a second core
    while this process compiles a system's kernels.  ``entry`` ("module:function") is a
    function that compiles them by calling them (``qp.compile_solver``).  A separate kernel of
    that package (the solver's large parts, ``jit(separate=True)``) that this process then finds
    missing from the cache waits for the helper and loads what it wrote
    (``_KernelCache.load_overload``); if the helper failed, it is compiled here.  The package's
    small kernels are compiled here, not waited for: the shield's batch allocates the solver's
    work arrays with one at its construction, seconds before its first solve.

    Nothing is started, and False returned, where the helper has nothing to add: ``probe`` is
    compiled or loaded in this process or its cache entry exists already, or was considered
    before; the kernels are not cached (no writable folder, or ``NUMBA_DISABLE_JIT``); the
    process has one core; or ``GEOCBF_COMPILE_HELPER`` is "0" (the helpers run with it, and
    ``geocbf compile``'s workers, which schedule the solver themselves)."""
    module, function = entry.split(":")
    package = probe.py_func.__module__.rpartition(".")[0] if hasattr(probe, "py_func") else ""
    if not package or package in _considered or os.environ.get(HELPER_VARIABLE) == "0":
        return False
    _considered.add(package)
    cache = getattr(probe, "_cache", None)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if not sys.executable or cores < 2 or not isinstance(cache, _KernelCache) or probe.overloads:
        return False
    if cache._cache_file._load_index():  # entries of this code: nothing to compile
        return False
    # The folder holding the package (geocbf_gym/systems/ is two below it), first on the
    # helper's path: it imports the same code as this process, however this one found it.
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    path = os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])
    environment = os.environ | {HELPER_VARIABLE: "0", "PYTHONPATH": path}
    if numba.config.CACHE_DIR:  # the same cache folder as this process, however it was set
        environment["NUMBA_CACHE_DIR"] = numba.config.CACHE_DIR
    command = [sys.executable, "-c", f"import {module}; {module}.{function}()"]
    try:
        helper = subprocess.Popen(
            command, env=environment, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
    except OSError as error:  # no process could be started: this process compiles everything
        _log.debug("no compile helper for %s: %s", package, error)
        return False
    _helpers[package] = helper
    _say(f"geocbf_gym: compiling {package}'s kernels in a helper process beside this one ({HELPER_VARIABLE}=0: not)")
    return True


def _wait_for_helper(module: str) -> bool:
    """If a helper of :func:`compile_beside` compiles ``module``'s package, wait until it is done
    (at most ``_HELPER_SECONDS``, then stop it) and return True: its kernels are in the cache
    now, unless it failed."""
    package = next((p for p in _helpers if module == p or module.startswith(p + ".")), None)
    if package is None:
        return False
    helper = _helpers.pop(package)
    try:
        helper.wait(timeout=_HELPER_SECONDS)
    except subprocess.TimeoutExpired:
        helper.kill()
        helper.wait()
    return True
