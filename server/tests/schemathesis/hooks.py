"""Schemathesis hooks for pthink's server: the facts JSON Schema cannot state.

- A frame must decode: the schema says `data` is base64 (or a binary part), not that the bytes
  are a PNG. Schema-valid frame data is replaced by a real image of the declared size, so that
  the fuzzer reaches the agent instead of stopping at the decoder; everything else stays as
  generated (schema-violating data is left alone, so the negative checks still see it).
- The served model takes a limited number of instruction tokens (`PTHINK_MAX_TOKENS`,
  default 192). Positive cases over it are dropped: the server answers 400 bad_instruction
  for them, as its schema says in words.
"""

import base64
import binascii
import os
import re
import struct
import zlib

import schemathesis
from schemathesis.core.parameters import ParameterLocation
from schemathesis.transport.serialization import Binary

MAX_TOKENS = int(os.environ.get("PTHINK_MAX_TOKENS", "192"))
# The word-level tokenizer's pre-tokenizer (HF `Whitespace`).
TOKEN = re.compile(r"\w+|[^\w\s]+")


def png(width: int, height: int) -> bytes:
    raw = b"".join(b"\x00" + b"\x80" * (3 * width) for _ in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def size(meta) -> tuple:
    w, h = meta.get("width"), meta.get("height")
    # JSON Schema's integers include 269.0.
    ok = all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and v == int(v) and 1 <= v <= 4096
        for v in (w, h)
    )
    # Keep a valid declared size valid, but small enough for the body limit.
    return (min(int(w), 64), min(int(h), 64)) if ok else None


def with_frames(body):
    if not isinstance(body, dict):
        return body
    img = body.get("image")
    if isinstance(img, dict) and isinstance(img.get("data"), str):
        try:
            base64.b64decode(img["data"], validate=True)
        except (binascii.Error, ValueError):
            return body
        wh = size(img)
        fmt = img.get("format")
        if wh is not None:
            img["width"], img["height"] = wh
        w, h = wh or (4, 4)
        if fmt == "rgb8" and wh is not None:
            img["data"] = base64.b64encode(b"\x80" * (w * h * 3)).decode()
        elif fmt in ("png", "jpeg"):
            img["format"] = "png"
            img["data"] = base64.b64encode(png(w, h)).decode()
    elif isinstance(img, (bytes, bytearray, str)) or type(img).__name__ == "Binary":
        meta = body.get("request")
        wh = size(meta) if isinstance(meta, dict) else None
        if wh is not None:
            meta["width"], meta["height"] = wh
        # As schemathesis's own binary strings: the case is revalidated after the hook, and
        # plain bytes are not a JSON Schema string (the case would count as negative).
        body["image"] = Binary(png(*(wh or (4, 4))))
    return body


def within_token_limit(body):
    if not isinstance(body, dict):
        return True
    parts = [body, body.get("request")]
    for p in parts:
        if isinstance(p, dict) and isinstance(p.get("instruction"), str):
            if len(TOKEN.findall(p["instruction"])) > MAX_TOKENS:
                return False
    return True


def negative_body(case) -> bool:
    meta = getattr(case, "meta", None)
    return meta is not None and (
        meta.generation.mode.is_negative or meta.is_negative_at(ParameterLocation.BODY)
    )


# Every phase applies case hooks (the stateful phase after it has filled in the values its
# links carry).
@schemathesis.hook
def map_case(context, case):
    if not isinstance(case.body, dict):
        return case
    if isinstance(case.body.get("image"), dict):
        # A JSON frame, negative cases included: every field `with_frames` touches stays as
        # valid (or as invalid) as it was, so a negative case keeps its violation. Skipping
        # negative cases missed the stateful phase's, whose violation a link's value had
        # overwritten (`episode_id`): positive by the time they were sent, with the generated
        # bytes still declared a JPEG.
        case.body = with_frames(case.body)
    elif not negative_body(case):
        # A multipart frame, positive cases only: a negative one may lack its `image` part or
        # carry it under another name, and a new frame would repair that.
        case.body = with_frames(case.body)
        # schemathesis revalidates an edited body, and one holding binary data can never pass
        # its validator (`contains_binary`), so a positive multipart case would count as
        # negative. The new frame is as schema-valid as the one it replaces: keep the case's
        # generation-time verdict.
        case._record_starting_state()
    return case


def sendable(body) -> bool:
    """False for a multipart body with an empty array as a field: the multipart encoder sends
    no part for it, so the request that reaches the server has lost the violation that made
    the case negative (CI saw `request: []` go out as an image-only step, rightly answered
    200)."""
    if not isinstance(body, dict) or isinstance(body.get("image"), dict):
        return True
    return not any(v == [] for v in body.values())


@schemathesis.hook
def filter_case(context, case):
    return within_token_limit(case.body) and sendable(case.body)
