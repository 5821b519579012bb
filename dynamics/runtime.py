"""Process-level JAX settings for entry points (command lines, benchmarks, notebooks, tests).

Library modules never call this: enabling float64 or changing XLA flags is the application's
choice. Call `configure()` at the start of a program, before the first JAX computation.
"""

from __future__ import annotations

import os

SMALL_LOOP_BYTES = 10_000_000
"""XLA CPU compiles a while loop that touches fewer bytes than this as one function (see below)."""


def recommended_cpu_flags(small_loop_bytes: int | None = SMALL_LOOP_BYTES) -> tuple[str, ...]:
    """The XLA CPU flags we recommend (measured with jax 0.10.2 on 2 cores).

    - ``--xla_cpu_use_fusion_emitters=false``: XLA's newer CPU fusion emitter recomputes shared
      subexpressions of large scalar DAGs (the RNEA, its Jacobians, the LWPR update): a batched
      RNEA took 60-80 us per state with it and 0.55 us without, a batched 6x18 Jacobian
      250-600 us against 10-20 us.
    - ``xla_cpu_small_while_loop_byte_threshold`` (an ``--xla_backend_extra_options`` key;
      XLA's default is 1 kB): a while loop (a ``lax.scan``, a ``fori_loop``, or the loop that a
      scatter expands into) that touches fewer bytes is compiled as one function, instead of
      running its body as a graph of separate kernels at about 100 ns of dispatch each.
      `SMALL_LOOP_BYTES` (10 MB) covers the write-back of an LWPR update's active rows into
      the store and brax's inner loops: the closed loop with the full prior ran 685 -> 306 us
      per step, CT 212 -> 45 us, one output's LWPR update 13,000 -> 20,000-25,000 per second,
      with results equal to round-off. The price is compile time where a whole scan falls under the
      threshold: small models (a test's 16-slot learner) compile their entire run as one
      function, 2-3x slower; larger thresholds do that to the paper's closed loop too (40 MB:
      64 s instead of 20 s to compile, 178 instead of 227 us per step with the full prior).
      ``None`` leaves XLA's default.
    """
    flags = ("--xla_cpu_use_fusion_emitters=false",)
    if small_loop_bytes is None:
        return flags
    return flags + (
        f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={small_loop_bytes}",
    )


def compilation_cache_dir() -> str:
    """Where the command lines keep compiled programs: ``$JAX_COMPILATION_CACHE_DIR`` (JAX's own
    variable) if set, else ``~/.cache/jlwpr/jax``."""
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "jlwpr", "jax")


def configure(
    *,
    x64: bool = True,
    cpu_flags: bool = True,
    small_loop_bytes: int | None = SMALL_LOOP_BYTES,
    threads: int | None = None,
    compilation_cache: str | None = None,
) -> None:
    """Enable float64 and the recommended XLA CPU flags (`recommended_cpu_flags`) for this process.

    XLA reads ``XLA_FLAGS`` once, when the backend starts: call this before any JAX computation.
    Flags the user already set in ``XLA_FLAGS`` are kept (`with_cpu_flags`).

    ``threads`` sizes the CPU client's intra-op thread pool (XLA reads the ``NPROC`` environment
    variable; a value the user set wins; None: one thread per core). One thread suits a single
    closed loop, whose kernels are too small to split: on 2 cores the paper's loop with the full
    prior ran 227 us per step with one thread and 387 us with two, where XLA splits the
    all-slot passes over both cores and waits for the second.

    ``compilation_cache`` (a folder, e.g. `compilation_cache_dir()`) turns on JAX's persistent
    compilation cache: a program that compiled for more than a second is written there and read
    back by the next process that compiles it (the closed loops of ``python -m sweeps.paper``
    take most of a quick run to compile). An empty string or ``JLWPR_NO_COMPILATION_CACHE=1``
    in the environment leaves it off.
    """
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        os.environ.setdefault("NPROC", str(threads))
    if cpu_flags:
        flags = recommended_cpu_flags(small_loop_bytes)
        os.environ["XLA_FLAGS"] = with_cpu_flags(os.environ.get("XLA_FLAGS", ""), flags)
    if x64 or compilation_cache:
        import jax

        if x64:
            jax.config.update("jax_enable_x64", True)
        if compilation_cache and not os.environ.get("JLWPR_NO_COMPILATION_CACHE"):
            jax.config.update("jax_compilation_cache_dir", compilation_cache)


def with_cpu_flags(xla_flags: str, flags: tuple[str, ...] | None = None) -> str:
    """``xla_flags`` plus each of ``flags`` (default: `recommended_cpu_flags()`) not set there.

    ``--xla_backend_extra_options`` holds one comma-separated map: our key is merged into the
    user's map (a second occurrence of the flag would replace it), unless the user set that key.
    """
    out = xla_flags.split()
    for flag in recommended_cpu_flags() if flags is None else flags:
        name, _, value = flag.partition("=")
        given = [i for i, f in enumerate(out) if f.partition("=")[0] == name]
        if not given:
            out.append(flag)
        elif name == "--xla_backend_extra_options":
            i = given[-1]
            options = out[i].partition("=")[2]
            if value.partition("=")[0] not in {o.partition("=")[0] for o in options.split(",")}:
                out[i] = f"{name}={options},{value}" if options else flag
    return " ".join(out)


def host_devices(n: int) -> None:
    """Split the CPU backend into ``n`` host devices (``--xla_force_host_platform_device_count``).

    Work sharded over `jax.devices()` (e.g. a sweep's configurations) then runs on ``n`` CPU
    threads in parallel; other backends ignore the flag. Call it before JAX starts.
    """
    if n < 1:
        raise ValueError(f"the number of host devices must be >= 1, got {n}")
    if n > 1:
        current = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{current} --xla_force_host_platform_device_count={n}".strip()
