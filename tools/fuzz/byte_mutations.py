"""Mutations that know no format: bit flips, interesting byte values, truncation, chunk
duplication / deletion / insertion / moves, and numbers of a text header replaced by
interesting tokens.

Each mutator ``m_*(rng, case, fname=None)`` edits ``case.files`` in place and returns a
description, or None where it does not apply (then nothing was changed).
"""
from __future__ import annotations

import random
import re


_INT_VALUES = (0, 1, 2, 3, 7, 8, 16, 0x7f, 0x80, 0xff, 0x100, 0x7fff, 0x8000, 0xffff, 0x10000,
               4096, 16384, 16385, 1 << 24, 0x7fffffff, 0x80000000, 0xffffffff, 1 << 32,
               (1 << 63) - 1, 1 << 63, (1 << 64) - 1, -1, -2, -128, -32768)
NUM_TOKENS = ("-1", "0", "-0", "1", "2", "3", "0.5", "1e-30", "1e-320", "7", "255", "256", "4096",
              "16384", "16385", "65535", "65536", "100000", "2147483647", "2147483648", "4294967295",
              "4294967296", "9223372036854775807", "9223372036854775808", "18446744073709551616",
              "99999999999999999999999999", "1e30", "1e308", "1e309", "-1e308", "-2147483648",
              "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "0x10", "1,5", "1.2.3", "", " ", "abc",
              "-", "+", "1e", "١", "\x00", "0" * 400)
STR_TOKENS = ("", " ", "\x00", "\t", "\x1b[31mred\x1b[0m", "\r", "a\nb", "\x85", "\u2028", "é", "ü" * 50,
              "\xff\xfe", "%s%n%x", "{}", "'", '"', "\\", "..", "/", "/dev/zero", "/dev/null",
              "x" * 5000, "LOCAL", "True", "False", "none", "???")


def _pick_file(rng: random.Random, case) -> str:
    names = sorted(case.files)
    if case.main in case.files and rng.random() < 0.75:
        return case.main
    return rng.choice(names)


def _pos(rng: random.Random, data: bytes, header_len: int) -> int:
    n = len(data)
    if n == 0:
        return 0
    hl = header_len or n
    if rng.random() < 0.7:
        return rng.randrange(min(hl, n))
    return rng.randrange(n)


def m_bitflip(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = bytearray(case.files[fname])
    if not d:
        return None
    k = rng.choice((1, 1, 2, 4, 8, 32))
    hl = case.header_len if fname == case.main else 0
    for _ in range(k):
        p = _pos(rng, d, hl)
        d[p] ^= 1 << rng.randrange(8)
    case.files[fname] = bytes(d)
    return f"bitflip x{k} in {fname}"


def m_bytes(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = bytearray(case.files[fname])
    if not d:
        return None
    hl = case.header_len if fname == case.main else 0
    width = rng.choice((1, 1, 2, 4, 8))
    v = rng.choice(_INT_VALUES) % (1 << (8 * width))
    endian = rng.choice("<>")
    b = v.to_bytes(width, "little" if endian == "<" else "big")
    p = _pos(rng, d, hl)
    d[p:p + width] = b
    case.files[fname] = bytes(d[:max(len(d), p + width)])
    return f"bytes {b.hex()} at {p} in {fname}"


def m_truncate(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = case.files[fname]
    if not d:
        return None
    r = rng.random()
    p = rng.randrange(len(d)) if r < 0.6 else (len(d) - rng.randrange(1, min(len(d), 64) + 1) if r < 0.85 else 0)
    case.files[fname] = d[:p]
    return f"truncate {fname} at {p}/{len(d)}"


def m_chunk(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = case.files[fname]
    if len(d) < 2:
        return None
    a = rng.randrange(len(d))
    n = rng.choice((1, 2, 4, 8, 16, 64, 256, 4096))
    b = min(len(d), a + n)
    op = rng.choice(("dup", "del", "insert", "move", "zero"))
    if op == "dup":
        d = d[:b] + d[a:b] * rng.choice((1, 2, 16)) + d[b:]
    elif op == "del":
        d = d[:a] + d[b:]
    elif op == "insert":
        ins = bytes(rng.randrange(256) for _ in range(n))
        d = d[:a] + ins + d[a:]
    elif op == "move":
        c = rng.randrange(len(d))
        piece = d[a:b]
        rest = d[:a] + d[b:]
        c = min(c, len(rest))
        d = rest[:c] + piece + rest[c:]
    else:
        d = d[:a] + b"\0" * (b - a) + d[b:]
    case.files[fname] = d
    return f"chunk-{op} [{a}:{b}] in {fname}"


_NUM_RE = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def text_region(case, fname) -> tuple[int, int]:
    d = case.files[fname]
    if fname == case.main and case.header_len:
        return 0, min(case.header_len, len(d))
    if fname.endswith(".npy"):
        try:
            return 10, d.index(b"\n") + 1
        except ValueError:
            return 0, len(d)
    return 0, min(len(d), 1 << 16)


def m_text_number(rng, case, fname=None):
    """Replace 1-3 numbers of a text header by interesting tokens."""
    fname = fname or _pick_file(rng, case)
    d = case.files[fname]
    lo, hi = text_region(case, fname)
    nums = list(_NUM_RE.finditer(d, lo, hi))
    if not nums:
        return None
    descr = []
    for m in sorted(rng.sample(nums, min(len(nums), rng.choice((1, 1, 1, 2, 3)))),
                    key=lambda m: -m.start()):
        tok = rng.choice(NUM_TOKENS).encode("utf-8")
        d = d[:m.start()] + tok + d[m.end():]
        descr.append(f"{m.group().decode()}->{tok[:20]!r}")
    case.files[fname] = d
    return f"text-number {', '.join(descr)} in {fname}"
