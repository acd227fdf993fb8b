"""Limits on what a client can make the daemon hold, send or log, and the text helpers that enforce them.

Everything a query carries is bounded before it is kept or written anywhere: the payload
(:data:`MAX_QUERY_PAYLOAD`), an estop's reason (:data:`MAX_REASON` characters, control characters escaped:
one log line stays one line), what a refusal quotes of a payload (:data:`MAX_EXCERPT`), the latched faults
(:data:`MAX_FAULTS`).
"""
from __future__ import annotations

import json
import re
import unicodedata

MAX_QUERY_PAYLOAD = 64 * 1024   # bytes of one query's payload (estop too: an oversized one is applied, its reason cut)
MAX_REASON = 200                # characters of an estop reason, as logged and latched in ``faults``
MAX_EXCERPT = 60                # characters of a client's text quoted in a refusal
MAX_REPLY_REASON = 1000         # characters of any reply's ``reason``
MAX_FIELD = 1024                # characters of any other string field of a payload
MAX_FAULTS = 16                 # latched faults kept: the first half and the newest (the rest counted)
ELLIPSIS = "…"


def _escape(ch: str) -> str:
    code = ord(ch)
    if ch == "\n":
        return "\\n"
    if ch == "\r":
        return "\\r"
    if ch == "\t":
        return "\\t"
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}"


def _needs_escape(ch: str) -> bool:
    return unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp", "Cs")


def printable(text, limit: int = MAX_REASON) -> str:
    """``text`` as one line of at most ``limit`` characters: control and format characters (newlines,
    escape sequences, bidirectional overrides) written as ``\\n``, ``\\x1b``, ``\\u202e``; cut with "…"."""
    text = str(text)
    out, n = [], 0
    for ch in text:
        piece = _escape(ch) if _needs_escape(ch) else ch
        if n + len(piece) > limit:
            while out and n + len(ELLIPSIS) > limit:
                n -= len(out.pop())
            out.append(ELLIPSIS)
            break
        out.append(piece)
        n += len(piece)
    return "".join(out)


def excerpt(text, limit: int = MAX_EXCERPT) -> str:
    """A short, printable quote of a client's text for a refusal (``repr``-like, cut)."""
    return printable(text, limit)


_REASON = re.compile(rb'"reason"\s*:\s*"((?:[^"\\]|\\.){0,%d})' % (4 * MAX_REASON))


def reason_prefix(payload: bytes) -> str | None:
    """The start of the ``"reason"`` string in an (oversized, unparsed) estop payload, or None: read from
    its first :data:`MAX_QUERY_PAYLOAD` bytes only."""
    m = _REASON.search(payload[:MAX_QUERY_PAYLOAD])
    if m is None:
        return None
    raw = m.group(1)
    for cut in range(len(raw), max(-1, len(raw) - 12), -1):    # an escape cut in half: drop its start
        try:
            return json.loads(b'"' + raw[:cut] + b'"')
        except ValueError:
            continue
    return raw.decode("utf-8", "replace")
