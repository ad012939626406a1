"""Fingerprints of generated arrays that hold on every CPU.

A sha256 of float bytes is a digest of one CPU's vector code paths: numpy's ``arctan2``,
``sin`` and ``cos`` take other routines with AVX-512 than without (or on ARM), and the last
bit of a result moves. So a fingerprint has two parts:

- ``exact``: sha256 of everything that is exact on any machine: names, dtypes and shapes, the
  bytes of integer and boolean arrays, where floats are NaN or infinite, and any extra bytes
  given (the random generator's state: how many numbers were drawn).
- ``floats``: per field, three sums over the finite float values of every array added under
  that name: the plain sum, a position-weighted sum (the weights are exact binary fractions
  that differ along the whole run, so a swapped or reordered value shows), and the sum of
  absolute values. Two fingerprints match when the exact parts are equal and each sum is
  within ``RTOL`` x the absolute sum of the reference.

``RTOL = 1e-9`` is far above the rounding of float64 sums (about 1e-16 per term) and far below
any real change: one value drawn differently, one draw more or less (which also changes the
exact part), a value off by 1e-6 of the field's magnitude.
"""

from __future__ import annotations

import hashlib

import numpy as np

RTOL = 1e-9


class Fingerprint:
    """Accumulates arrays into an exact digest and per-field float sums."""

    def __init__(self) -> None:
        self._h = hashlib.sha256()
        self.floats: dict[str, list[float]] = {}
        self._offset: dict[str, int] = {}

    def bytes(self, b: bytes) -> None:
        self._h.update(b)

    def add(self, name: str, a) -> None:
        a = np.asarray(a)
        self._h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        if a.dtype.kind != "f":
            self._h.update(np.ascontiguousarray(a).tobytes())
            return
        flat = a.astype(np.float64).ravel()
        finite = np.isfinite(flat)
        for where in (finite, np.isnan(flat), flat == np.inf):  # not NaN's bits: CPU-specific
            self._h.update(np.packbits(where).tobytes())
        off = self._offset.get(name, 0)
        self._offset[name] = off + flat.size
        i = np.arange(off, off + flat.size, dtype=np.int64)
        w = 1.0 + ((i * 40503) % 65536) / 65536.0  # exact in float64
        v = np.where(finite, flat, 0.0)
        s = self.floats.setdefault(name, [0.0, 0.0, 0.0])
        s[0] += float(v.sum())
        s[1] += float((w * v).sum())
        s[2] += float(np.abs(v).sum())

    def to_dict(self) -> dict:
        return {
            "exact": self._h.hexdigest(),
            "floats": {k: list(v) for k, v in self.floats.items()},
        }


def differences(got: dict, ref: dict, rtol: float = RTOL) -> list[str]:
    """What differs between two :meth:`Fingerprint.to_dict`; empty when they match."""
    out = []
    if got["exact"] != ref["exact"]:
        out.append("exact part (integers, shapes, NaN positions or generator state) differs")
    if set(got["floats"]) != set(ref["floats"]):
        out.append(f"float fields {sorted(got['floats'])} != {sorted(ref['floats'])}")
    for name in sorted(set(got["floats"]) & set(ref["floats"])):
        g, r = got["floats"][name], ref["floats"][name]
        tol = rtol * max(r[2], 1e-300)
        for label, x, y in zip(("sum", "weighted sum", "abs sum"), g, r, strict=True):
            if abs(x - y) > tol:
                out.append(f"{name}: {label} {x!r} vs {y!r} (tolerance {tol:.3g})")
    return out
