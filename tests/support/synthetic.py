"""Synthetic UART telemetry for tests and benchmarks: ``$T``/``$R``/``$S`` records and session files.

Deterministic pseudo-telemetry (sines plus seeded noise), built by the UART codec byte for
byte as a device sends it, written with the recorder's own chunk encoding.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from app.core.kdlog import FORMAT_VERSION, KIND_EVENT, KIND_META, KIND_RX, MAGIC, chunk_bytes, encode_json
from protocol.types import TICK_S
from protocol.uart.codec import encode_frame_unchecked


def synthetic_frames(n_samples: int, *, seed: int = 0, tick0: int = 0, t0_s: float = 0.0
                     ) -> list[tuple[float, int, bytes]]:
    """``(t_s, kind, frame)`` records of ``n_samples`` 100 Hz ``$T``/``$R`` pairs (+ ``$S`` each second)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n_samples)
    t = k * TICK_S
    base = np.stack([np.sin(2 * np.pi * f * t + p) for f, p in ((0.2, 0.0), (1.0, 1.0), (2.0, 2.0))], 1)
    theta = np.rint(base * 5000 + rng.normal(0, 3, (n_samples, 3))).astype(np.int64)
    rest = np.rint(rng.normal(0, 2000, (n_samples, 12))).astype(np.int64)
    rest[:, 9:] = np.clip(rest[:, 9:] // 4, -1000, 1000)
    t_vals = np.concatenate([theta, rest], 1).tolist()
    ref = np.rint(base * 5000).astype(np.int64)
    r_vals = np.concatenate([ref, ref // 3], 1).tolist()
    out = []
    for i in range(n_samples):
        tick = (tick0 + i) & 0xFFFFFFFF
        ts = t0_s + i * TICK_S
        out.append((ts, KIND_RX, encode_frame_unchecked(f"T,{tick}," + ",".join(map(str, t_vals[i])))))
        out.append((ts + 1e-5, KIND_RX, encode_frame_unchecked(f"R,{tick}," + ",".join(map(str, r_vals[i])))))
        if tick % 100 == 0:
            out.append((ts + 2e-5, KIND_RX, encode_frame_unchecked(f"S,{tick},JPOS,1,16800,0,0")))
    return out


def write_synthetic_session(path: str | os.PathLike, n_samples: int, *, seed: int = 0, tick0: int = 0,
                            chunk_s: float = 0.25) -> Path:
    """Write a session file of :func:`synthetic_frames` in chunks of ``chunk_s`` of telemetry."""
    path = Path(path)
    records = synthetic_frames(n_samples, seed=seed, tick0=tick0)
    head = (0.0, KIND_META, encode_json({"type": "session", "format_version": FORMAT_VERSION,
                                         "link": "synthetic", "protocol": "uart"}))
    per_chunk = max(1, int(round(chunk_s / TICK_S)) * 2)
    with open(path, "wb") as f:
        f.write(MAGIC)
        f.write(chunk_bytes([head]))
        for i in range(0, len(records), per_chunk):
            f.write(chunk_bytes(records[i : i + per_chunk]))
        f.write(chunk_bytes([(records[-1][0] if records else 0.0, KIND_EVENT, b'{"type":"end"}')]))
    return path
