"""What a run's numbers depend on beyond its config: the machine and the library versions.

    host_description()   {"cpu", "isa", "cores", "python", "jax", "jaxlib", "mujoco", "xla_flags"}
    hosts_match(hosts)   True / False, or None when a record is missing or predates a field

XLA:CPU compiles for the widest vector extension the CPU has (AVX-512 on some x86 hosts, AVX2 on
others), and the float results of those programs differ in their last bits. Contact dynamics
amplify that: the same scripted-expert episode specs, rendered by `data_pipelines.generate` on two
hosts that differ only in their vector extension, give demonstrations of other lengths (measured
on 32 scene-A episodes: 6453 steps at AVX-512 against 6493 with
`XLA_FLAGS=--xla_cpu_max_isa=AVX2` on the same machine), and the same chains end at other lengths
in closed loop (measured earlier: 6 of 16 chains ended at another length on another
machine). The model name alone ("AMD EPYC") does not tell such hosts apart, so the record
holds the vector extension and any `XLA_FLAGS` too.
"""
from __future__ import annotations

import os
import platform
from collections.abc import Sequence

# the x86 vector extensions XLA:CPU targets, widest first (as /proc/cpuinfo's flags spell them)
X86_VECTOR_EXTENSIONS = ("avx512f", "avx2", "avx", "sse4_2")


def _cpuinfo() -> tuple[str | None, set[str]]:
    """(model name, flags) from /proc/cpuinfo; (None, set()) where it cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.readlines()
    except OSError:
        return None, set()
    name, flags = None, set()
    for ln in lines:
        key, _, value = ln.partition(":")
        key = key.strip().lower()
        if key == "model name" and name is None:
            name = value.strip()
        elif key in ("flags", "features") and not flags:  # x86 / aarch64 spelling
            flags = set(value.split())
    return name, flags


def vector_extension(flags: set[str]) -> str | None:
    """The widest x86 vector extension among `flags` (e.g. "avx512f", "avx2"); on aarch64 "sve" or
    "asimd" (NEON); None when none is known."""
    for ext in X86_VECTOR_EXTENSIONS + ("sve", "asimd"):
        if ext in flags:
            return ext
    return None


def host_description() -> dict:
    """{"cpu", "isa", "cores", "python", "jax", "jaxlib", "mujoco", "xla_flags"}: the CPU's model
    name, its widest vector extension (`vector_extension`), the core count, the library versions
    and the `XLA_FLAGS` in effect (None when unset). One machine repeats a run chain for chain and
    a dataset bit for bit; another vector extension or another library version does not."""
    name, flags = _cpuinfo()
    versions = {}
    for mod in ("jax", "jaxlib", "mujoco"):
        try:
            versions[mod] = __import__(mod).__version__
        except (ImportError, AttributeError):
            versions[mod] = None
    return {"cpu": name or platform.processor() or platform.machine(), "isa": vector_extension(flags),
            "cores": os.cpu_count(), "python": platform.python_version(), **versions,
            "xla_flags": os.environ.get("XLA_FLAGS") or None}


def hosts_match(hosts: Sequence[dict | None]) -> bool | None:
    """Whether every record in `hosts` names the same host: None when one is missing or the records
    hold different fields (one predates a field, so it cannot say), else whether all are equal."""
    if not hosts or any(h is None for h in hosts):
        return None
    if any(set(h) != set(hosts[0]) for h in hosts):
        return None
    return all(h == hosts[0] for h in hosts)
