"""Batch evaluation: the one place where batching, chunking and sharding live.

:func:`map_chunked` streams a batch of N items through every local device in fixed-size chunks:
each chunk is split across the devices with ``jax.sharding`` (a 1-D mesh, axis ``"batch"``),
computed by one compiled function, and copied back into a preallocated host array while the next
chunk is already running. Whole chunks start on a 64-byte boundary of the inputs, where
``jax.device_put`` places them without a copy; the last chunk (the rest, padded) is assembled on
the host. Peak memory is therefore the output plus a few chunks, independent of N; the inputs may
be NumPy memory maps.

:func:`batch_inverse_dynamics` applies it to the lumped inverse dynamics (eq. 2-13), by default
through the closed-form structure-of-arrays formulation :mod:`ttrs_jax.fast_dynamics` (same
numbers as ``vmap(inverse_dynamics)`` to round-off, about 1e-13 N in float64).

All cores on a CPU
------------------
Fastest: call :func:`use_multi_output_fusion` and :func:`use_all_cpu_cores` before the first JAX
computation of the process (both set process-wide XLA options, which the library never touches on
import). With multi-output fusion XLA stores shared intermediates once instead of recomputing them
in every loop, and each device computes its share of a chunk block by block (a loop over
:data:`DEFAULT_BLOCK_SIZE` samples, intermediates in cache) on one core, hence one host device per
core (speed-ups in ``benchmarks/results.md``, runs T-W). The blocks are used only where a probe
compile shows multi-output fusions (:func:`multi_output_fusion_active`): without them blocks are
slower.

Without these calls nothing is needed either: one CPU device runs XLA's independent loops on its
thread pool (1.4-1.8 of 2 cores). Neither setting can be made for the library's executables alone:
multi-output fusion is a key of XLA's ``xla_backend_extra_options`` map, which ``jax.jit``'s
``compiler_options`` cannot set (they set no map field of ``DebugOptions``), and the device
count is fixed when the backend starts (``benchmarks/results.md``, fast by default). The device
count can also be set before Python starts::

    XLA_FLAGS=--xla_force_host_platform_device_count=$(nproc) python my_script.py

CPU executables are compiled with :data:`CPU_COMPILER_OPTIONS` (512-bit vectors where the CPU
has them), passed to ``jax.jit`` for these functions only.

On GPUs nothing is needed either: every local GPU is used.

Small batches
-------------
Up to :data:`SMALL_BATCH` samples (no ``devices`` given), :func:`batch_inverse_dynamics` and the
trajectory metrics skip the chunks, the placement and the shape inference: :func:`single_call`
pads the inputs, cast to the robot's dtype, to one of a few lengths (:func:`bucket_length`)
and makes one jitted call on JAX's default device (same numbers as the chunked path to
round-off). On CPUs a program of fewer than 4096 samples is compiled with
:data:`SINGLE_CALL_CPU_OPTIONS` too: its loops are not split over XLA's thread pool, whose
hand-offs cost more than they gain at these sizes.

Precision: float32 robots (``robot.astype(jnp.float32)``) compute in float32; forces then agree
with float64 to about 3e-7 of the largest force along the paper's helix (``tests/test_batch.py``
checks 1e-6; near a singularity the error grows as the conditioning falls). The inputs
are cast to the robot's dtype (:attr:`ttrs_jax.Robot.dtype`).
"""

from __future__ import annotations

import functools
import math
import os
import re
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from .errors import InputError

DEFAULT_CHUNK_SIZE = 1 << 14
"""Samples per chunk without blocks (all devices together): big enough to amortise dispatch (see
``benchmarks/results.md``, scaling vs chunk size), small enough for caches and memory; rounded by
:func:`chunk_length` to 16 x an odd number of samples per device (16400 on one device)."""

def _cpu_count_in(cpu_list: str) -> int:
    """Number of CPUs in a Linux CPU list such as ``"0-3,8"``."""
    count = 0
    for part in cpu_list.strip().split(","):
        first, _, last = part.partition("-")
        count += int(last or first) - int(first) + 1
    return count


def per_core_l2_bytes(cache_dir: str = "/sys/devices/system/cpu/cpu0/cache") -> int | None:
    """Level-2 cache of CPU 0 [bytes] divided among the CPUs that share it (Linux sysfs), or None
    where unknown."""
    import glob

    for folder in sorted(glob.glob(f"{cache_dir}/index*")):
        try:
            with open(f"{folder}/level") as level:
                if level.read().strip() != "2":
                    continue
            with open(f"{folder}/size") as size:
                text = size.read().strip().upper()
            scale = {"K": 1 << 10, "M": 1 << 20}.get(text[-1:], 1)
            total = int(text.rstrip("KM")) * scale
            try:
                with open(f"{folder}/shared_cpu_list") as shared:
                    sharing = _cpu_count_in(shared.read())
            except OSError:
                sharing = 1
            return total // max(1, sharing)
        except (OSError, ValueError):
            continue
    return None


def block_size_for_cache(l2_bytes: int | None) -> int:
    """Samples per block for a per-core L2 cache of ``l2_bytes`` bytes: the power of two at or
    below L2 / 1 KiB within 256 .. 1024, less 8 (504 when unknown)."""
    # 2^k - 8: arrays exactly 4 KiB apart alias in L1 (benchmarks/results.md, runs T-W).
    if not l2_bytes:
        return 504
    return (1 << min(10, max(8, (int(l2_bytes) // 1024).bit_length() - 1))) - 8


DEFAULT_BLOCK_SIZE = block_size_for_cache(per_core_l2_bytes())
"""Samples per block of :func:`batch_inverse_dynamics`'s closed-form model on CPU devices with
multi-output fusion (``map_chunked(block_size=...)``): :func:`block_size_for_cache` of this
machine's level-2 cache."""
BLOCKED_CHUNK_SIZE = 1 << 17
"""Largest default samples per chunk when blocks are used (the blocks keep the intermediates in
cache, so larger chunks only amortise the per-call cost; run L in ``benchmarks/results.md``);
rounded up to whole blocks by :func:`chunk_length`."""

SMALL_BATCH = 1024
"""Largest batch (samples) that :func:`batch_inverse_dynamics` and the trajectory metrics compute
in one jitted call on the default device (:func:`map_chunked`'s ``small_batch``), without chunks,
placement or shape inference: up to here the per-call cost of that machinery is a large part of
the call; at 4096 samples neither path was faster (``benchmarks/results.md``, small batches)."""

_MIN_BUCKET = 64
_MIN_ITEMS_BUCKET_SAMPLES = 4096  # fewest samples of a trajectory bucket without multi-output fusion: XLA:CPU
# compiles smaller programs slower, and from here on its thread-pool split pays (results.md, S16-6, S16-7)


def usable_cores() -> int:
    """Number of CPU cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def use_all_cpu_cores(count: int | None = None) -> bool:
    """Give JAX one CPU device per core (default :func:`usable_cores`), so that
    :func:`map_chunked` shards over all of them. Returns True when it took effect.

    Must run before the first JAX computation of the process (``import jax`` and
    ``import ttrs_jax`` are fine): it sets ``jax_num_cpu_devices``. Does nothing, returning
    False, when the backend is already initialised or when ``XLA_FLAGS`` already sets
    ``--xla_force_host_platform_device_count`` (the user's choice wins). GPUs are unaffected.
    Scripts call it (see the README's batch section); library functions never do.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return False
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", max(1, int(count or usable_cores())))
    except (RuntimeError, AttributeError, KeyError):  # backend already up, or an old JAX
        return False
    return True


MULTI_OUTPUT_FUSION_FLAG = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"
"""The ``XLA_FLAGS`` entry set by :func:`use_multi_output_fusion`."""


def use_multi_output_fusion() -> bool:
    """Turn on XLA:CPU's multi-output loop fusion for this process. Returns True when it took effect.

    By default XLA's CPU backend gives every fused loop one output, so each value stored to memory
    recomputes its whole expression tree. With it, :func:`batch_inverse_dynamics` and the
    trajectory metrics compute each device's share of a chunk in cache-sized blocks
    (``map_chunked``'s ``block_size``) on one core: use it with :func:`use_all_cpu_cores`
    (``benchmarks/results.md``, runs T-W).

    A process-wide backend setting (it goes into ``XLA_FLAGS``, which XLA reads once, when its
    backend starts): call it before the first JAX computation (``import jax`` and ``import
    ttrs_jax`` are fine). Does nothing, returning False, when the backend is already up, when
    ``XLA_FLAGS`` already sets ``--xla_backend_extra_options`` (the user's choice wins), or when a
    GPU/TPU plugin is installed (the option is for the CPU compiler; untested elsewhere).
    ``ttrs batch`` and ``ttrs identify`` call it; library functions never do.
    """
    from importlib.util import find_spec

    flags = os.environ.get("XLA_FLAGS", "")
    if (_backends_started() or "xla_backend_extra_options" in flags
            or find_spec("jax_plugins") is not None or find_spec("libtpu") is not None):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {MULTI_OUTPUT_FUSION_FLAG}".strip()
    return True


def use_synchronous_dispatch() -> bool:
    """Run this process's single-device CPU computations on the calling thread. Returns True when
    it took effect.

    By default JAX's CPU client hands every computation to a worker thread and the caller waits
    for it: a wake-up of another core both ways, which on a small batch can cost more than the
    computation (``benchmarks/results.md``, S16-9). Sharded computations (several CPU devices, as
    after :func:`use_all_cpu_cores`) stay asynchronous.
    Python then waits for each computation, so it only helps scripts that wait for the results
    anyway (every ``ttrs_jax`` batch function does: it returns NumPy arrays).

    A process-wide setting (``jax.config``'s ``jax_cpu_enable_async_dispatch``, read when the CPU
    backend starts): call it before the first JAX computation. Does nothing, returning False, when
    the backend is already up or this JAX has no such option. Library functions never call it.
    """
    import jax

    if _backends_started():
        return False
    try:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    except (AttributeError, KeyError):  # an older JAX
        return False
    return True


def _backends_started() -> bool:
    """Whether JAX's backends are up (``XLA_FLAGS`` is read once, when they start)."""
    # JAX has no public query for this; jax.config's own "set before the backend" checks use
    # this private one. The one use of jax._src in the project.
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # moved in a later JAX: assume not started (the flag then may not apply)
        return False
    return backends_are_initialized()


def local_mesh(devices: Sequence[Any] | None = None):
    """A 1-D ``jax.sharding.Mesh`` over ``devices`` (default every local device), axis ``"batch"``."""
    import jax

    devices = list(jax.local_devices() if devices is None else devices)
    return jax.sharding.Mesh(np.array(devices), ("batch",))


CPU_COMPILER_OPTIONS: dict[str, Any] = {"xla_cpu_prefer_vector_width": 512}
"""XLA options for the functions :func:`map_chunked` compiles for CPU devices (only those
executables; no global flag is touched). XLA's CPU backend otherwise asks LLVM for 256-bit
vectors; 512 bits pay off on AVX-512 CPUs (``benchmarks/results.md``, runs E-G), and LLVM caps
it at the widest vectors the CPU has, so it is harmless elsewhere. Set to ``{}`` before the first
call to get XLA's defaults."""

SINGLE_CALL_CPU_OPTIONS: dict[str, Any] = {"xla_disable_hlo_passes": "cpu-parallel-task-assigner"}
"""XLA options added to :data:`CPU_COMPILER_OPTIONS` for :func:`single_call`'s executables of
fewer than 4096 samples only (the single-sample buckets; trajectory buckets only with
multi-output fusion, :func:`bucket_length`): without the pass that splits a loop into tasks for
XLA's intra-op thread pool, a small batch runs on the calling thread alone
(``benchmarks/results.md``, small batches). Larger programs keep the pass: there the split uses
every core of a CPU device."""

_COMPILED: dict[Any, Any] = {}
_SHAPES: dict[Any, Any] = {}
_MAX_SHAPES = 256


def _abstract_key(tree) -> tuple:
    """Hashable description of a pytree's structure and of its leaves' shapes and dtypes
    (values are not part of it): what ``jax.eval_shape`` of a fixed function depends on."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple(
        (
            tuple(np.shape(x)),
            np.dtype(getattr(x, "dtype", None) or np.result_type(x)).str,
            bool(getattr(x, "weak_type", False)),
        )
        for x in leaves
    )


def _output_shapes(fn, replicated, probe):
    """Output shapes of the compiled ``_columns_stacked(fn)`` for ``replicated`` (``keep`` first)
    and ``probe`` (``jax.eval_shape``), cached per function, pytree structure, leaf shapes and
    dtypes, and x64 mode (tracing again on every call would dominate small batches)."""
    import jax

    key = (fn, _abstract_key(tuple(replicated)), _abstract_key(tuple(probe)), bool(jax.config.jax_enable_x64))
    shapes = _SHAPES.get(key)
    if shapes is None:
        shapes = jax.eval_shape(_columns_stacked(fn), *replicated, *probe)
        if len(_SHAPES) >= _MAX_SHAPES:
            _SHAPES.clear()
        _SHAPES[key] = shapes
    return shapes


def multi_output_fusion_active() -> bool:
    """Whether XLA's CPU compiler emits multi-output loop fusions in this process (see
    :func:`use_multi_output_fusion`): compiles a two-output probe once and looks at its fusion."""
    global _MULTI_OUTPUT_FUSION
    if _MULTI_OUTPUT_FUSION is None:
        import jax
        import jax.numpy as jnp

        def probe(x):
            shared = jnp.sin(x) * x
            return shared + 1.0, shared * 2.0

        with jax.default_device(jax.devices("cpu")[0]):
            text = jax.jit(probe).lower(np.zeros(256, np.float32)).compile().as_text()
        _MULTI_OUTPUT_FUSION = re.search(r"= \([^)]*\) fusion\(", text) is not None
    return _MULTI_OUTPUT_FUSION


_MULTI_OUTPUT_FUSION: bool | None = None


def in_blocks(fn, n_replicated: int, block_size: int):
    """``fn`` applied block by block (``block_size`` items) to one device's share of a chunk (a
    multiple of ``block_size`` by :func:`chunk_length`, or at most one block), in a loop that
    stops after ``blocks[0]`` blocks (a runtime [1] int32 after the replicated arguments): the
    blocks past the share's real items are not computed (their rows stay zero)."""
    import jax
    import jax.numpy as jnp

    def blocked(*args):
        replicated, blocks, batched = args[:n_replicated], args[n_replicated], args[n_replicated + 1:]
        n = batched[0].shape[0]
        if n <= block_size:
            return fn(*replicated, *batched)
        count = n // block_size
        if count * block_size != n:
            raise ValueError(f"a share of {n} items is not a whole number of blocks of {block_size}")
        one = [jax.ShapeDtypeStruct((block_size,) + b.shape[1:], b.dtype) for b in batched]
        shapes = jax.eval_shape(lambda *bs: fn(*replicated, *bs), *one)
        rows = jax.tree_util.tree_map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), shapes)

        def block(i, rows):
            start = i * block_size
            y = fn(*replicated, *(jax.lax.dynamic_slice_in_dim(b, start, block_size) for b in batched))
            return jax.tree_util.tree_map(
                lambda r, v: jax.lax.dynamic_update_slice_in_dim(r, v, start, 0), rows, y)

        return jax.lax.fori_loop(0, jnp.clip(blocks[0], 0, count), block, rows)

    return blocked


def _on_cpu(mesh) -> bool:
    return all(d.platform == "cpu" for d in mesh.devices.flat)


def _effective_block_size(mesh, block_size: int | None) -> int | None:
    """``block_size`` where blocks pay off (CPU devices with multi-output fusion), else None."""
    return block_size if block_size and _on_cpu(mesh) and multi_output_fusion_active() else None


def _columns_stacked(fn, store: bool = True):
    """``fn`` with every plain tuple of [chunk] columns in its output stacked on the device into
    one [chunk, k] array of NumPy's common type (a complex column gives two: real, imaginary),
    behind a leading ``keep`` argument (a runtime True). With ``store`` (CPU devices) the columns
    are stored first (:func:`ttrs_jax.fast_dynamics.materialize` on ``keep``): a stack of unstored
    columns makes XLA's CPU backend compute every column inside one concatenate loop
    (``benchmarks/results.md``, notes of runs O-R). Stacked rows go to the host as one contiguous
    copy per device share, instead of k strided column writes per chunk on the host."""
    import jax
    import jax.numpy as jnp

    from .fast_dynamics import materialize, unpack_pairs

    def stacked(keep, *args):
        def stack(leaf):
            if not _is_columns(leaf):
                return leaf
            real = np.result_type(*(np.zeros((), c.dtype).real for c in leaf))
            columns = unpack_pairs(materialize(leaf, keep) if store else leaf)
            return jnp.stack([c.astype(jax.dtypes.canonicalize_dtype(real)) for c in columns], axis=1)

        return jax.tree_util.tree_map(stack, fn(*args), is_leaf=_is_columns)

    return stacked


def _compiled(fn, mesh, n_replicated: int, n_batched: int, block_size: int | None = None):
    """The jitted, sharded ``_columns_stacked(fn)``, cached. With ``block_size``, blocks per device
    (:func:`in_blocks`), and a [devices] int32 argument before the batched ones: how many blocks
    each device computes."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    options = dict(CPU_COMPILER_OPTIONS) if _on_cpu(mesh) else {}
    devices = tuple(d.id for d in mesh.devices.flat)
    key = (fn, devices, n_replicated, n_batched, tuple(sorted(options.items())), block_size)
    if key not in _COMPILED:
        rep = NamedSharding(mesh, PartitionSpec())
        data = NamedSharding(mesh, PartitionSpec("batch"))
        local = _columns_stacked(fn, store=_on_cpu(mesh))
        n_replicated += 1  # keep
        if block_size:  # each device loops over its own share (shard_map), block by block
            n_batched += 1  # blocks to compute per device
            local = jax.shard_map(
                in_blocks(local, n_replicated, block_size), mesh=mesh,
                in_specs=(PartitionSpec(),) * n_replicated + (PartitionSpec("batch"),) * n_batched,
                out_specs=PartitionSpec("batch"), check_vma=False,  # the loop's zero rows are per device
            )
        _COMPILED[key] = (
            jax.jit(local, in_shardings=(rep,) * n_replicated + (data,) * n_batched, out_shardings=data,
                    compiler_options=options or None),
            rep,
            data,
        )
    return _COMPILED[key]


_PLACED: dict[Any, Any] = {}
_MAX_PLACED = 32


def placed_replicated(replicated, sharding):
    """``replicated`` (pytrees of arrays) placed on ``sharding``'s devices, cached by value (leaf
    bytes, shapes, dtypes, tree structure): placing a robot's ~15 leaves on every call would
    dominate small batches (``benchmarks/results.md``, notes of runs O-R)."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(jax.tree_util.tree_map(np.asarray, replicated))
    key = (treedef, sharding, bool(jax.config.jax_enable_x64),  # float64 values become float32 without x64
           tuple((a.dtype.str, a.shape, a.tobytes()) for a in leaves))
    placed = _PLACED.get(key)
    if placed is None:
        if len(_PLACED) >= _MAX_PLACED:
            _PLACED.clear()
        placed = _PLACED[key] = jax.device_put(jax.tree_util.tree_unflatten(treedef, leaves), sharding)
    return placed


def default_chunk_size(n: int, block_size: int | None) -> int:
    """:data:`DEFAULT_CHUNK_SIZE`; with blocks, big chunks but about 8 of them at least, so that
    the transfers overlap the computation: the power of two at or above N / 8 within
    DEFAULT_CHUNK_SIZE .. BLOCKED_CHUNK_SIZE (one of 4 sizes, so that varying N reuse 4 shapes
    instead of compiling one per N; ``benchmarks/results.md``, notes of runs O-R)."""
    if not block_size:
        return DEFAULT_CHUNK_SIZE
    return min(BLOCKED_CHUNK_SIZE, max(DEFAULT_CHUNK_SIZE, 1 << (max(1, n // 8) - 1).bit_length()))


def default_samples_per_chunk(n_samples: int, devices: Sequence[Any] | None = None) -> int:
    """Samples per chunk that :func:`map_chunked` picks for the closed-form model's ``n_samples``
    on ``devices`` (default all local): :data:`DEFAULT_CHUNK_SIZE`, or with blocks (CPU devices with
    multi-output fusion) a power of two near N / 8 up to :data:`BLOCKED_CHUNK_SIZE`. For callers
    whose items are groups of samples (the trajectory metrics)."""
    return default_chunk_size(n_samples, _effective_block_size(local_mesh(devices), DEFAULT_BLOCK_SIZE))


def chunk_length(n: int, chunk_size: int, n_devices: int, block_size: int | None) -> int:
    """Chunk length, about ``chunk_size`` (for small N the next power of two >= N, so that varying
    small N reuse a few compilations), as the devices' shares: whole blocks of ``block_size`` on
    every device when a share holds more than one block, else 16 x an odd number of items per
    device (at most one block). Odd, so that a share's arrays never lie a multiple of 4 KiB apart
    (:func:`block_size_for_cache`; runs T-W in ``benchmarks/results.md``); 16, so that aligned
    shares of items of 4 bytes or more start on 64-byte boundaries (placed without a copy,
    :func:`aligned_offset`)."""
    bucket = max(_MIN_BUCKET, 1 << max(0, int(n - 1).bit_length()))
    length = min(max(1, int(chunk_size)), bucket)
    if block_size and length > n_devices * block_size:
        if n > n_devices * block_size:
            multiple = n_devices * block_size
            return -(-length // multiple) * multiple
        return n_devices * block_size  # one block per device holds them
    share = 16 * (-(-length // (16 * n_devices)) | 1)
    return n_devices * (min(share, block_size) if block_size else share)


_ALIGNMENT = 64
"""Host memory that XLA's CPU client places without a copy must start on a 64-byte boundary."""


def aligned_offset(batched, dtype) -> int:
    """First item from which the chunks of as many ``batched`` arrays as possible start on
    64-byte boundaries, so that ``jax.device_put`` places them on CPU devices without a copy (it
    aliases aligned host memory; NumPy's large arrays start 16 bytes past a boundary). 0 where no
    array qualifies (not a C-contiguous NumPy array of the computing dtype)."""
    votes: dict[int, int] = {}
    for b in batched:
        if not (isinstance(b, np.ndarray) and b.flags.c_contiguous and b.ndim >= 1 and b.shape[0] > 0):
            continue
        if _chunk_dtype(b, dtype) != b.dtype:
            continue  # cast on the host into an aligned array anyway (_chunk_rows)
        row, address = b.strides[0] if b.ndim > 1 else b.itemsize, b.ctypes.data
        for offset in range(_ALIGNMENT):
            if (address + offset * row) % _ALIGNMENT == 0:
                votes[offset] = votes.get(offset, 0) + 1
                break
    return max(votes, key=lambda o: (votes[o], -o)) if votes else 0


Shares = tuple[tuple[tuple[int, int], ...], ...]
"""One chunk of :func:`map_chunked`: per device, the (start, stop) ranges of the input items in
its share, in order (the share is padded to the chunk length / devices)."""


def _split_rows(ranges, parts: int) -> Shares:
    """``ranges`` of items cut into ``parts`` consecutive pieces of nearly equal size."""
    total = sum(stop - start for start, stop in ranges)
    bounds = [total * k // parts for k in range(parts + 1)]
    pieces = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        piece, position = [], 0
        for start, stop in ranges:
            first, last = max(lo, position), min(hi, position + stop - start)
            if last > first:
                piece.append((start + first - position, start + last - position))
            position += stop - start
        pieces.append(tuple(piece))
    return tuple(pieces)


def chunk_plan(n: int, length: int, n_devices: int, offset: int = 0) -> list[Shares]:
    """Every chunk's :data:`Shares`: whole chunks of ``length`` items from ``offset`` (aligned by
    :func:`aligned_offset`), then one chunk with the rest and the first ``offset`` items, split
    evenly over the devices (each device computes only the blocks its items need). ``offset`` is
    dropped where the rest would not fit one chunk."""
    if offset and (n <= length or (n - offset) % length + offset > length):
        offset = 0
    share = length // n_devices
    starts = range(offset, n - length + 1, length)
    rest = [(a, b) for a, b in ((offset + len(starts) * length, n), (0, offset)) if b > a]
    plan = [tuple(((s + d * share, s + (d + 1) * share),) for d in range(n_devices)) for s in starts]
    return plan + [_split_rows(rest, n_devices)] if rest else plan


def _aligned_empty(shape, dtype) -> np.ndarray:
    """An uninitialised NumPy array whose data starts on a 64-byte boundary (placed on CPU devices
    without a copy)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    raw = np.empty(nbytes + _ALIGNMENT, np.uint8)
    start = -raw.ctypes.data % _ALIGNMENT
    return raw[start:start + nbytes].view(dtype).reshape(shape)


def _chunk_dtype(b, dtype) -> np.dtype:
    """The dtype of ``b``'s chunks: ``dtype`` for floating ``b`` when given, else ``b``'s."""
    return np.dtype(dtype) if dtype is not None and np.dtype(b.dtype).kind == "f" else np.dtype(b.dtype)


def _chunk_rows(b, shares: Shares, share_length: int, dtype=None):
    """The rows of ``b`` that ``shares`` name, as one chunk of ``dtype`` (floating ``b`` only;
    default: keep): a view where they are one range of ``b`` needing no cast (placed without a copy
    when aligned), else an aligned copy with each share padded by repeating its last row (an empty
    share: ``b``'s first row)."""
    target = _chunk_dtype(b, dtype)
    if target == b.dtype and all(len(s) == 1 for s in shares):  # one range? (shares are in order)
        first, last = shares[0][0][0], shares[-1][0][1]
        if last - first == share_length * len(shares):
            return np.asarray(b[first:last])
    out = _aligned_empty((share_length * len(shares),) + tuple(b.shape[1:]), target)
    for d, share in enumerate(shares):
        position = d * share_length
        for start, stop in share or ((0, 1),):
            out[position:position + stop - start] = np.asarray(b[start:stop])
            position += stop - start
        out[position:(d + 1) * share_length] = out[position - 1]
    return out


def host_chunks(batched: Sequence[Any], chunk_size: int, dtype=None):
    """Yield (start, stop, chunk) over the leading axis of ``batched`` (arrays of a common
    leading length N): ``chunk`` holds each array's items start..stop-1 as a [chunk_size, ...]
    NumPy array (floating arrays cast to ``dtype``; default: keep), the last chunk padded by
    repeating its last item, so that one compiled function takes every chunk. For callers that
    reduce chunk by chunk on the host (e.g. normal equations), where :func:`map_chunked`'s
    per-item outputs do not fit."""
    batched = [b if hasattr(b, "shape") and hasattr(b, "dtype") else np.asarray(b) for b in batched]
    n = int(np.shape(batched[0])[0])
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)
        shares = (((start, stop),),)
        yield start, stop, [_chunk_rows(b, shares, chunk_size, dtype) for b in batched]


def _blocks_per_device(shares: Shares, block_size: int) -> np.ndarray:
    """[devices] int32: how many blocks of its share each device computes (:func:`in_blocks`
    skips the blocks that hold only padding)."""
    return np.asarray([-(-sum(b - a for a, b in share) // block_size) for share in shares], np.int32)


def _scatter_share(out, rows, ranges) -> None:
    """Write a device's rows of a chunk to ``out`` at the share's ``ranges`` (padding dropped)."""
    position = 0
    for start, stop in ranges:
        out[start:stop] = rows[position:position + stop - start]
        position += stop - start


def _checked_batch(batched) -> tuple[list, int]:
    """``batched`` as arrays (sequences converted by NumPy) and their common leading length N >= 1."""
    if not batched:
        raise InputError("map_chunked needs at least one batched array")
    n = int(np.shape(batched[0])[0])
    for b in batched:
        if int(np.shape(b)[0]) != n:
            raise InputError(f"batched arrays disagree on the leading length: {np.shape(b)[0]} != {n}")
    if n < 1:
        raise InputError("empty batch")
    return [b if hasattr(b, "shape") and hasattr(b, "dtype") else np.asarray(b) for b in batched], n


def _setup(fn, batched, replicated, chunk_size, devices, block_size):
    """What :func:`map_chunked` and :func:`resident_chunks` share: checked ``batched`` arrays, N,
    the effective block size, the chunk length, the compiled function, the data sharding and the
    placed replicated arguments (``keep`` first; placed once per value, :func:`placed_replicated`)."""
    batched, n = _checked_batch(batched)
    mesh = local_mesh(devices)
    block_size = _effective_block_size(mesh, block_size)
    if chunk_size is None:
        chunk_size = default_chunk_size(n, block_size)
    length = chunk_length(n, chunk_size, mesh.devices.size, block_size)
    jitted, rep_sharding, data_sharding = _compiled(fn, mesh, len(replicated), len(batched), block_size)
    replicated = placed_replicated((np.bool_(True),) + tuple(replicated), rep_sharding)
    return batched, n, block_size, length, jitted, data_sharding, replicated


def resident_chunks(fn: Callable, batched: Sequence[Any], replicated: Sequence[Any] = (), *,
                    chunk_size: int | None = None, devices: Sequence[Any] | None = None,
                    dtype: Any = None, block_size: int | None = None) -> Callable[[], list]:
    """:func:`map_chunked`'s computation with every chunk already on the devices: places all
    chunks of ``batched`` (same arguments and chunks as :func:`map_chunked`) and returns ``run``,
    a function of no arguments that calls the compiled chunk function on each and returns its
    outputs, left on the devices (per chunk, padded rows included). For timing the computation
    apart from the host copies, or for inputs that fit the devices' memory whole."""
    import jax

    batched, n, block_size, length, jitted, data_sharding, replicated = _setup(
        fn, batched, replicated, chunk_size, devices, block_size)
    n_dev = data_sharding.mesh.devices.size
    calls = []
    for shares in chunk_plan(n, length, n_dev):
        chunk = [jax.device_put(_chunk_rows(b, shares, length // n_dev, dtype), data_sharding)
                 for b in batched]
        if block_size:  # blocks per device, as map_chunked passes them
            chunk.insert(0, jax.device_put(_blocks_per_device(shares, block_size), data_sharding))
        calls.append(chunk)

    def run() -> list:
        return [jitted(*replicated, *chunk) for chunk in calls]

    return run


_SINGLE: dict[Any, Any] = {}


def _single_call_compiled(fn, on_cpu: bool, layout: tuple, small: bool):
    """``jax.jit`` of ``_columns_stacked(fn)`` for :func:`single_call` (default device), taking
    the batched arrays packed as ``layout`` says (:func:`_packed`), after the replicated ones,
    with :data:`SINGLE_CALL_CPU_OPTIONS` if ``small``; cached."""
    import jax

    options = {**(SINGLE_CALL_CPU_OPTIONS if small else {}), **CPU_COMPILER_OPTIONS} if on_cpu else {}
    key = (fn, on_cpu, layout, tuple(sorted(options.items())))
    jitted = _SINGLE.get(key)
    if jitted is None:
        stacked = _columns_stacked(fn, store=on_cpu)
        n_buffers = 1 + max(group for group, *_ in layout)

        def unpacked(keep, *args):
            buffers = args[len(args) - n_buffers:]
            batched = [_unpacked(buffers[group][start:stop], shape) for group, start, stop, shape in layout]
            return stacked(keep, *args[:len(args) - n_buffers], *batched)

        jitted = _SINGLE[key] = jax.jit(unpacked, compiler_options=options or None)
    return jitted


def _unpacked(rows, shape: tuple):
    """The items [length, *shape] that :func:`_packed` put in ``rows`` [k, length, m] (traced)."""
    import jax.numpy as jnp

    return jnp.moveaxis(rows.reshape(rows.shape[:2] + shape[:-1]), 0, -1).reshape(rows.shape[1:2] + shape)


@functools.cache
def _packing(trailing: tuple) -> tuple[tuple, tuple, tuple]:
    """For arrays of ``trailing`` ((trailing shape, dtype) each): the (dtype, values per item m)
    and the row count of each buffer of :func:`_packed`, and its layout."""
    groups, rows, layout = [], [], []
    for shape, t in trailing:
        key = (t, math.prod(shape[:-1]))
        if key not in groups:
            groups.append(key)
            rows.append(0)
        group, width = groups.index(key), shape[-1] if shape else 1
        layout.append((group, rows[group], rows[group] + width, shape))
        rows[group] += width
    return tuple(groups), tuple(rows), tuple(layout)


def _packed(arrays, dtypes, length: int) -> tuple[list, tuple]:
    """``arrays`` (leading length n) cast to ``dtypes`` and packed component-major into one host
    buffer per dtype and item size (one transfer each instead of one per array): an array of
    items [m..., k] fills k rows of its buffer [rows, length, m] (its last axis across rows,
    items and their samples along them, as the SoA code reads them); items past n repeat item
    n - 1. Returns the buffers and the layout: (buffer, first row, end row, trailing shape) per
    array."""
    n = arrays[0].shape[0]
    groups, rows, layout = _packing(tuple((a.shape[1:], t) for a, t in zip(arrays, dtypes, strict=True)))
    buffers = [np.empty((k, length, m), t) for (t, m), k in zip(groups, rows, strict=True)]
    for a, (group, start, stop, _) in zip(arrays, layout, strict=True):
        buffers[group][start:stop, :n] = a.reshape(n, groups[group][1], stop - start).transpose(2, 0, 1)
    for buffer in buffers if n else ():
        buffer[:, n:] = buffer[:, n - 1:n]
    return buffers, layout


@functools.cache
def _device_true():
    """The runtime ``keep`` of :func:`_columns_stacked`, an uncommitted JAX array (a host scalar
    would be copied to the device at every call)."""
    import jax

    return jax.device_put(np.True_)


def bucket_length(n: int, item_samples: int = 1, min_samples: int = _MIN_ITEMS_BUCKET_SAMPLES) -> int:
    """Rows :func:`single_call` computes for n items of ``item_samples`` samples each (varying
    small n reuse a few compilations). Single samples: p + 16 for the power of two p at or above
    n, at least 64 (80, 144, 272, ..., 4112), since arrays of a power-of-two length lie a
    multiple of 4 KiB apart and alias in the L1 cache (:func:`chunk_length`). Items of several
    samples (trajectories): the power of two at or above n, at least the fewest items that hold
    ``min_samples`` samples (default 4096: without multi-output fusion XLA:CPU compiles smaller
    programs slower)."""
    power = 1 << max(0, int(n - 1).bit_length())
    if item_samples == 1:
        return 16 * ((max(power, _MIN_BUCKET) // 16) | 1)
    fewest = -(-min_samples // item_samples)
    return fewest if n <= fewest else power


def single_call(fn: Callable, batched: Sequence[Any], replicated: Sequence[Any] = (), *,
                dtype: Any = None, item_samples: int = 1):
    """``fn(*replicated, *batched)`` in one jitted call on JAX's default device: the small-batch
    path of :func:`map_chunked` (same function contract, same outputs). The batched arrays, cast
    to ``dtype`` (floating ones; default: keep), are padded to :func:`bucket_length` rows (of
    ``item_samples`` samples each) by repeating the last item; the padded rows are dropped.
    ``replicated`` is passed to the jitted function as it is (JAX arrays stay where they are)."""
    import jax

    jitted, args, n = _single_call_prepared(fn, batched, replicated, dtype, item_samples)
    out = jitted(*args)

    def unpadded(x):
        return np.array(np.asarray(x)[:n])

    # One array (the forces) skips tree_map's cost.
    return unpadded(out) if isinstance(out, jax.Array) else jax.tree_util.tree_map(unpadded, out)


def single_call_executable(fn: Callable, batched: Sequence[Any], replicated: Sequence[Any] = (), *,
                           dtype: Any = None, item_samples: int = 1) -> tuple[Any, tuple]:
    """The program :func:`single_call` runs for these arguments, compiled
    (``jax.stages.Compiled``: ``as_text()``, ``cost_analysis()``), and its arguments (the padded
    outputs are ``compiled(*args)``): to inspect or time it alone."""
    jitted, args, _ = _single_call_prepared(fn, batched, replicated, dtype, item_samples)
    return jitted.lower(*args).compile(), args


def _single_call_prepared(fn, batched, replicated, dtype, item_samples) -> tuple[Any, tuple, int]:
    """:func:`single_call`'s jitted function, its arguments (``batched`` packed and padded on the
    host, :func:`_packed`) and N."""
    import jax

    n = int(np.shape(batched[0])[0])
    arrays = [np.asarray(b[0:n]) for b in batched]  # sliced first: lazy arrays load on indexing
    on_cpu = jax.default_backend() == "cpu"
    # With multi-output fusion, small trajectory programs compile no slower (benchmarks/results.md).
    fused = item_samples > 1 and on_cpu and multi_output_fusion_active()
    length = bucket_length(n, item_samples, 1 if fused else _MIN_ITEMS_BUCKET_SAMPLES)
    buffers, layout = _packed(arrays, [_chunk_dtype(a, dtype) for a in arrays], length)
    small = length * item_samples < _MIN_ITEMS_BUCKET_SAMPLES
    jitted = _single_call_compiled(fn, on_cpu, layout, small)
    return jitted, (_device_true(), *replicated, *buffers), n


def map_chunked(
    fn: Callable,
    batched: Sequence[Any],
    replicated: Sequence[Any] = (),
    *,
    chunk_size: int | None = None,
    devices: Sequence[Any] | None = None,
    dtype: Any = None,
    progress: Callable[[int], None] | None = None,
    block_size: int | None = None,
    small_batch: int | None = None,
    item_samples: int = 1,
):
    """``fn(*replicated, *batched_chunk)`` over chunks of the leading axis of ``batched``, streamed
    through all local devices; returns the outputs (a pytree) as NumPy arrays of leading length N.

    fn: a pure function whose every output has the chunk's leading axis (e.g. a ``vmap``); it
      is jitted once per chunk shape and mesh (reuse the same function object to hit the cache).
      An output that is a plain tuple of [chunk] arrays comes back as one [N, k] array (stacked
      on the devices, :func:`_columns_stacked`); a complex array in such a tuple is two columns,
      its real and imaginary parts (the packing of :func:`ttrs_jax.fast_dynamics.pack_pairs`,
      which makes XLA compute both in one loop).
    batched: arrays (NumPy, memory maps or JAX) with a common leading length N >= 1.
    replicated: pytrees of arrays passed whole to every device (e.g. the robot); converted to NumPy
      and placed on the devices once per value (cached across calls), so keep them small.
    chunk_size: items per chunk over all devices together; rounded up to equal shares per device
      (16 x an odd number of items, or whole blocks, :func:`chunk_length`). The last chunk's items are
      spread evenly over the devices, each share padded by repeating its last item; padded
      results are dropped (with blocks, padding-only blocks are not computed).
      Default :data:`DEFAULT_CHUNK_SIZE`; with blocks the power of two at or above N / 8 within
      DEFAULT_CHUNK_SIZE .. :data:`BLOCKED_CHUNK_SIZE` (a single padded chunk would idle the copy
      and the compute).
    dtype: cast floating inputs to it on the host (default: keep).
    progress: called with the number of items finished after each chunk.
    block_size: on CPU devices with multi-output fusion (:func:`use_multi_output_fusion`), each
      device computes its share of a chunk in blocks of this many items (:func:`in_blocks`), whose
      intermediates stay in cache; ignored otherwise (without that fusion, blocks are slower).
    small_batch: batches of at most this many samples (N x ``item_samples``; ``devices`` left at
      its default, at most ``chunk_size`` items: one chunk anyway) are computed by
      :func:`single_call` instead (one jitted call on the default device; same outputs).
      Default: never.
    item_samples: samples per item (e.g. a trajectory's), for ``small_batch`` and the rows
      :func:`single_call` pads to.
    """
    import jax

    if small_batch and devices is None:
        checked, n = _checked_batch(batched)
        if n * item_samples <= small_batch and (chunk_size is None or chunk_size >= n):
            out = single_call(fn, checked, replicated, dtype=dtype, item_samples=item_samples)
            if progress is not None:
                progress(n)
            return out
    batched, n, block_size, length, jitted, data_sharding, replicated = _setup(
        fn, batched, replicated, chunk_size, devices, block_size)
    # One chunk: its host (NumPy) arrays go straight into the jitted call, which places them by
    # its in_shardings. Several chunks: each by an explicit device_put (faster than host
    # arguments with several devices, benchmarks/results.md).
    several = n > length
    share_length = length // data_sharding.mesh.devices.size
    plan = chunk_plan(n, length, data_sharding.mesh.devices.size,
                       aligned_offset(batched, dtype) if several else 0)
    placed_blocks: dict[bytes, Any] = {}

    def blocks_of(shares):
        count = _blocks_per_device(shares, block_size)
        key = count.tobytes()
        if key not in placed_blocks:
            placed_blocks[key] = jax.device_put(count, data_sharding) if several else count
        return [placed_blocks[key]]

    def launch(shares):
        chunk = [_chunk_rows(b, shares, share_length, dtype) for b in batched]
        if several:  # an aligned host slice is placed without a copy (see aligned_offset)
            chunk = [jax.device_put(a, data_sharding) for a in chunk]
        return shares, jitted(*replicated, *(blocks_of(shares) if block_size else ()), *chunk)

    probe = [jax.ShapeDtypeStruct((length,) + tuple(b.shape[1:]), _chunk_dtype(b, dtype)) for b in batched]
    shapes = _output_shapes(fn, replicated, probe)
    leaves, treedef = jax.tree_util.tree_flatten(shapes)
    outputs = [np.empty((n,) + tuple(s.shape[1:]), dtype=s.dtype) for s in leaves]

    def collect(pending):
        shares, result = pending
        for out, leaf in zip(outputs, jax.tree_util.tree_leaves(result), strict=True):
            for shard in leaf.addressable_shards:  # one contiguous copy per device's share
                share = shares[(shard.index[0].start or 0) // share_length]
                _scatter_share(out, np.asarray(shard.data), share)
        if progress is not None:
            progress(sum(b - a for share in shares for a, b in share))

    pending = None
    for shares in plan:
        current = launch(shares)  # dispatched asynchronously: overlaps the copy-back of the previous
        if pending is not None:
            collect(pending)
        pending = current
    collect(pending)
    return jax.tree_util.tree_unflatten(treedef, outputs)


def _is_columns(x) -> bool:
    return type(x) is tuple and len(x) > 0 and all(hasattr(c, "shape") for c in x)


class BatchResult(NamedTuple):
    """Per-sample results of :func:`batch_inverse_dynamics_detailed` (NumPy, leading axis N).

    actuator_forces: [N, 6] Q1..Q6 [N]. actuated_joints: [N, 6] q1..q6 [m].
    actuated_velocities: [N, 6] (m/s). rod_sines: [N, 3]. conditioning: [N]. valid: [N] bool.
    """

    actuator_forces: np.ndarray
    actuated_joints: np.ndarray
    actuated_velocities: np.ndarray
    rod_sines: np.ndarray
    conditioning: np.ndarray
    valid: np.ndarray


def _fast_chunk(robot, poses, pose_dots, pose_ddots):
    from .fast_dynamics import inverse_dynamics_soa, pack_pairs

    r = inverse_dynamics_soa(robot, poses.T, pose_dots.T, pose_ddots.T)
    # Tuples of columns, assembled on the host; two per complex array (one XLA loop for both).
    return BatchResult(*(pack_pairs(x) if type(x) is tuple else x for x in r))


def _reference_chunk(robot, poses, pose_dots, pose_ddots):
    import jax

    from .dynamics import inverse_dynamics_detailed

    r = jax.vmap(inverse_dynamics_detailed, (None, 0, 0, 0))(robot, poses, pose_dots, pose_ddots)
    s = r.joint_state
    return BatchResult(r.actuator_forces, s.joints[:, :6], s.joint_velocities[:, :6],
                       s.rod_sines, r.conditioning, r.valid)


def _forces_only(chunk_fn):
    def fn(robot, poses, pose_dots, pose_ddots):
        return chunk_fn(robot, poses, pose_dots, pose_ddots).actuator_forces

    return fn


_METHODS = {"fast": _fast_chunk, "reference": _reference_chunk}
_BLOCK_SIZES = {"fast": DEFAULT_BLOCK_SIZE, "reference": None}
_FORCES = {name: _forces_only(f) for name, f in _METHODS.items()}


def forces_function(method: str = "fast") -> Callable:
    """The function :func:`batch_inverse_dynamics` maps over a batch with ``method``:
    ``(robot, poses, pose_dots, pose_ddots)`` [chunk, 6] each -> the actuator forces (a tuple of
    columns, :func:`map_chunked`'s contract). The same object every time, so that
    :func:`single_call_executable` or :func:`map_chunked` of it reuse the compiled programs."""
    _check_method(method)
    return _FORCES[method]


def _check_method(method: str):
    if method not in _METHODS:
        raise InputError(f"method must be one of {', '.join(_METHODS)}, got {method!r}")


def _check_inputs(poses, pose_dots, pose_ddots):
    for name, a in (("poses", poses), ("pose_dots", pose_dots), ("pose_ddots", pose_ddots)):
        if len(np.shape(a)) != 2 or np.shape(a)[1] != 6:
            raise InputError(f"{name} must have shape (N, 6), got {np.shape(a)}")
    if not np.shape(poses)[0] == np.shape(pose_dots)[0] == np.shape(pose_ddots)[0]:
        raise InputError("poses, pose_dots and pose_ddots must have the same length")


def _run_method(runner, chunk_fns, robot, poses, pose_dots, pose_ddots, method, **options):
    """``runner`` (:func:`map_chunked` or :func:`resident_chunks`) of ``chunk_fns[method]`` on
    the checked pose inputs, in the robot's dtype, with the method's block size."""
    _check_inputs(poses, pose_dots, pose_ddots)
    _check_method(method)
    return runner(chunk_fns[method], (poses, pose_dots, pose_ddots), (robot,),
                  dtype=robot.dtype, block_size=_BLOCK_SIZES[method], **options)


def batch_inverse_dynamics(robot, poses, pose_dots, pose_ddots, *, chunk_size: int | None = None,
                           method: str = "fast", devices: Sequence[Any] | None = None,
                           progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Actuator forces Q1..Q6 [N, 6] (N, newtons) for poses, pose_dots, pose_ddots [N, 6].

    Chunked and sharded over every local device (:func:`map_chunked`); memory is the output
    plus a few chunks. Up to :data:`SMALL_BATCH` samples (``devices`` not given), one jitted
    call on the default device instead (:func:`single_call`). ``method="fast"`` (default) uses
    :mod:`ttrs_jax.fast_dynamics`, ``"reference"`` uses ``vmap(inverse_dynamics)``; both agree
    to round-off. Computes in the robot's dtype. Returns a NumPy array; for gradients
    differentiate the JAX functions themselves.
    Check validity with :func:`batch_inverse_dynamics_detailed`.
    """
    return _run_method(map_chunked, _FORCES, robot, poses, pose_dots, pose_ddots, method,
                       chunk_size=chunk_size, devices=devices, progress=progress, small_batch=SMALL_BATCH)


def resident_inverse_dynamics(robot, poses, pose_dots, pose_ddots, *, chunk_size: int | None = None,
                              method: str = "fast", devices: Sequence[Any] | None = None):
    """:func:`resident_chunks` of :func:`batch_inverse_dynamics`: ``run()`` computes the actuator
    forces of every chunk from inputs already on the devices and leaves them there (the
    conditions of a loop over arrays in memory; benchmarks time it)."""
    return _run_method(resident_chunks, _FORCES, robot, poses, pose_dots, pose_ddots, method,
                       chunk_size=chunk_size, devices=devices)


def batch_inverse_dynamics_detailed(robot, poses, pose_dots, pose_ddots, *,
                                    chunk_size: int | None = None, method: str = "fast",
                                    devices: Sequence[Any] | None = None,
                                    progress: Callable[[int], None] | None = None) -> BatchResult:
    """Like :func:`batch_inverse_dynamics`, returning a :class:`BatchResult` (forces, actuated
    joints and velocities, rod sines, conditioning, validity of every sample)."""
    return _run_method(map_chunked, _METHODS, robot, poses, pose_dots, pose_ddots, method,
                       chunk_size=chunk_size, devices=devices, progress=progress, small_batch=SMALL_BATCH)
