"""The messages of the external machine protocol (docs/machine-protocol.md), both sides.

One JSON object per line. Requests ``{"id", "op", ...}``, replies ``{"id", "ok": true, ...}``
or ``{"id", "ok": false, "error": {"code", "message"}}``, events ``{"event", ...}``. This
module only encodes, decodes and checks shapes; what a message means is the client's
(external.py) and the server's (server.py) business.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from dataclasses import dataclass, field

PROTOCOL = "planner-machine/1"
MAX_LINE_BYTES = 16 << 20  # a state blob of a large plate is tens of kB; frames travel as paths

ERROR_CODES = ("bad_request", "unknown_op", "unsupported_protocol", "bad_state", "layer_mismatch",
               "out_of_bounds", "no_state", "not_ready", "machine_fault")
STATUSES = ("idle", "paused", "running", "finished", "stopped")

# Field types: "int", "number", "string", "bool", "object", "array"; "?" suffix: may be null.
# A field name in REQUESTS / REPLIES is required; unknown fields are ignored (forward compatible).
REQUESTS: dict[str, dict[str, str]] = {
    "hello": {"protocol": "string", "client": "string"},
    "start": {"parts": "array", "layers": "array", "resume_from_layer": "int?", "seed": "int?"},
    "set_power": {"layer": "int", "power_w": "object"},
    "run_layer": {"layer": "int"},
    "hold": {"seconds": "number"},
    "snapshot": {},
    "state": {},
    "restore": {"blob": "string?", "layer": "int"},
    "ping": {},
    "stop": {"reason": "string"},
}
_TIME = {"time_s": "number"}
REPLIES: dict[str, dict[str, str]] = {
    "hello": {"protocol": "string", "machine": "string", "capabilities": "object"},
    "start": {"layer": "int", "status": "string", **_TIME},
    "set_power": {"pause_s": "number", **_TIME},
    "run_layer": {"layer": "int", "t_start_s": "number", "t_exposed_s": "number", "t_recoated_s": "number",
                  "status": "string", **_TIME},
    "hold": {"held_s": "number", **_TIME},
    "snapshot": {"frame": "string?", "frame_time_s": "number", "seq": "int", **_TIME},
    "state": {"blob": "string?", **_TIME},
    "restore": {"layer": "int", **_TIME},
    "ping": {"status": "string", "layer": "int", **_TIME},
    "stop": {"status": "string", **_TIME},
}

# The planner's timeouts [s] per op; a machine may set its own in capabilities.timeouts_s.
# hold waits its seconds on top (a real machine holds in real time).
DEFAULT_TIMEOUTS_S = {"hello": 60.0, "start": 600.0, "set_power": 60.0, "run_layer": 1800.0, "hold": 60.0,
                      "snapshot": 30.0, "state": 30.0, "restore": 120.0, "ping": 10.0, "stop": 30.0}
HEARTBEATS_MISSED = 3  # lines a heartbeating machine may miss before it counts as hung


class ProtocolError(Exception):
    """A message that breaks the protocol; ``code`` is the error code a server replies with."""

    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.message = message
        self.code = code

    def __str__(self) -> str:
        return self.message


# -- lines ---------------------------------------------------------------------------------------


def encode(msg: dict) -> str:
    """One message -> one line (with its newline). Floats round-trip exactly; NaN is refused."""
    try:
        return json.dumps(msg, allow_nan=False, separators=(",", ":")) + "\n"
    except ValueError:
        raise ProtocolError(f"message {_short(msg)} holds NaN or infinity, which JSON cannot carry") from None
    except TypeError as exc:
        raise ProtocolError(f"message {_short(msg)} is not JSON: {exc}") from None


def decode(line: str | bytes) -> dict:
    """One line -> one message (a JSON object), or ProtocolError saying what is wrong with it."""
    if isinstance(line, bytes):
        if len(line) > MAX_LINE_BYTES:
            raise ProtocolError(f"line of {len(line)} bytes, more than {MAX_LINE_BYTES}")
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError:
            raise ProtocolError(f"line is not UTF-8: {line[:60]!r}") from None
    text = line.strip()
    if not text:
        raise ProtocolError("empty line")
    try:
        msg = json.loads(text, parse_constant=_no_constant)
    except ValueError as exc:
        raise ProtocolError(f"not JSON ({exc}): {text[:80]!r}") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"not a JSON object: {text[:80]!r}")
    return msg


def _no_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


# -- building --------------------------------------------------------------------------------------


def request(id_: int, op: str, **fields) -> dict:
    msg = {"id": id_, "op": op, **fields}
    check_request(msg)
    return msg


def ok(id_: int | None, **fields) -> dict:
    return {"id": id_, "ok": True, **fields}


def error(id_: int | None, code: str, message: str) -> dict:
    return {"id": id_, "ok": False, "error": {"code": code, "message": message}}


def event(kind: str, **fields) -> dict:
    return {"event": kind, **fields}


def b64encode(blob: bytes | None) -> str | None:
    return None if blob is None else base64.b64encode(blob).decode("ascii")


def b64decode(text: str | None, what: str = "blob") -> bytes | None:
    if text is None:
        return None
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError):
        raise ProtocolError(f"{what} is not base64") from None


# -- checking ----------------------------------------------------------------------------------------


def _type_ok(value, kind: str) -> bool:
    if kind.endswith("?"):
        if value is None:
            return True
        kind = kind[:-1]
    if kind == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if kind == "string":
        return isinstance(value, str)
    if kind == "bool":
        return isinstance(value, bool)
    if kind == "object":
        return isinstance(value, dict)
    if kind == "array":
        return isinstance(value, list)
    raise ValueError(kind)


_NAMES = {"int": "an integer", "number": "a finite number", "string": "a string", "bool": "true or false",
          "object": "an object", "array": "an array"}


def _check_fields(msg: dict, schema: dict[str, str], where: str) -> None:
    for name, kind in schema.items():
        if name not in msg:
            raise ProtocolError(f"{where}: missing field {name!r}")
        if not _type_ok(msg[name], kind):
            want = _NAMES[kind.rstrip("?")] + (" or null" if kind.endswith("?") else "")
            raise ProtocolError(f"{where}: {name} = {_short(msg[name])} is not {want}")


def check_request(msg: dict) -> tuple[int, str]:
    """(id, op) of a valid request; ProtocolError (with the code to reply) otherwise."""
    id_ = msg.get("id")
    if not _type_ok(id_, "int"):
        raise ProtocolError(f"request {_short(msg)}: id must be an integer")
    op = msg.get("op")
    if not isinstance(op, str):
        raise ProtocolError(f"request {id_}: op must be a string")
    if op not in REQUESTS:
        raise ProtocolError(f"request {id_}: unknown op {op!r} (known: {', '.join(REQUESTS)})", "unknown_op")
    _check_fields(msg, REQUESTS[op], f"{op} request {id_}")
    if op == "set_power":
        for part, p in msg["power_w"].items():
            if not _type_ok(p, "number"):
                raise ProtocolError(f"set_power request {id_}: power_w[{part!r}] = {_short(p)} is not a finite number")
    if op == "start":
        first_last = msg["layers"]
        if len(first_last) != 2 or not all(_type_ok(v, "int") for v in first_last) or first_last[0] > first_last[1]:
            raise ProtocolError(f"start request {id_}: layers = {_short(first_last)} is not [first, last]")
        if not all(isinstance(p, str) for p in msg["parts"]):
            raise ProtocolError(f"start request {id_}: parts must be strings")
    if op == "hold" and msg["seconds"] < 0:
        raise ProtocolError(f"hold request {id_}: seconds = {msg['seconds']} is negative")
    return id_, op


def check_reply(msg: dict, op: str, id_: int) -> dict:
    """The results of a successful reply to request (op, id_).

    An error reply raises :class:`MachineReplyError`; a malformed one, ProtocolError.
    """
    where = f"reply to {op} (request {id_})"
    if msg.get("ok") is False:
        err = msg.get("error")
        if not isinstance(err, dict):
            raise ProtocolError(f"{where}: ok is false but error is not an object")
        code = err.get("code") if isinstance(err.get("code"), str) else "machine_fault"
        message = err.get("message") if isinstance(err.get("message"), str) else "(no message)"
        raise MachineReplyError(code, message)
    if msg.get("ok") is not True:
        raise ProtocolError(f"{where}: ok must be true or false, got {_short(msg.get('ok'))}")
    _check_fields(msg, REPLIES[op], where)
    if "status" in REPLIES[op] and msg["status"] not in STATUSES:
        raise ProtocolError(f"{where}: status {msg['status']!r} is not one of {', '.join(STATUSES)}")
    return msg


class MachineReplyError(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


# -- the handshake's capabilities ----------------------------------------------------------------------


@dataclass(frozen=True)
class MachineInfo:
    """What a machine says about itself in the handshake (docs/machine-protocol.md, hello)."""

    name: str
    protocol: str
    parts: dict[str, int]  # part id -> layers
    power_min_w: float
    power_max_w: float
    clock: str = "simulated"  # or "real"
    state: bool = False
    frame_shape: tuple[int, int] | None = None
    frame_formats: tuple[str, ...] = ("npy",)
    frame_dtype: str = "float32"  # what every frame file must hold (radiant K)
    latencies_s: dict[str, float] = field(default_factory=dict)
    heartbeat_s: float = 0.0
    timeouts_s: dict[str, float] = field(default_factory=dict)


def parse_hello(msg: dict) -> MachineInfo:
    """MachineInfo of a successful hello reply (already through check_reply)."""
    where = "hello reply"
    caps = msg["capabilities"]
    parts = caps.get("parts")
    if not isinstance(parts, list) or not parts:
        raise ProtocolError(f"{where}: capabilities.parts must be a non-empty array")
    by_id: dict[str, int] = {}
    for p in parts:
        if not isinstance(p, dict) or not isinstance(p.get("id"), str) or not _type_ok(p.get("layers"), "int"):
            raise ProtocolError(f"{where}: capabilities.parts entry {_short(p)} is not {{\"id\": str, \"layers\": int}}")
        by_id[p["id"]] = int(p["layers"])
    bounds = caps.get("bounds")
    power = bounds.get("power_w") if isinstance(bounds, dict) else None
    if not (isinstance(power, list) and len(power) == 2 and all(_type_ok(v, "number") for v in power)
            and power[0] <= power[1]):
        raise ProtocolError(f"{where}: capabilities.bounds.power_w must be [min, max] in W, got {_short(power)}")
    clock = caps.get("clock", "simulated")
    if clock not in ("simulated", "real"):
        raise ProtocolError(f"{where}: capabilities.clock {clock!r} is not 'simulated' or 'real'")
    frame = caps.get("frame") or {}
    shape = frame.get("shape") if isinstance(frame, dict) else None
    if shape is not None and not (isinstance(shape, list) and len(shape) == 2 and all(_type_ok(v, "int") for v in shape)):
        raise ProtocolError(f"{where}: capabilities.frame.shape must be [height, width], got {_short(shape)}")
    formats = frame.get("formats", ["npy"]) if isinstance(frame, dict) else ["npy"]
    dtype = frame.get("dtype", "float32") if isinstance(frame, dict) else "float32"
    if dtype not in ("float32", "float64"):
        raise ProtocolError(f"{where}: capabilities.frame.dtype {_short(dtype)}: frames hold radiant temperature "
                            "in K, expected 'float32' (or 'float64')")
    return MachineInfo(
        name=msg["machine"], protocol=msg["protocol"], parts=by_id,
        power_min_w=float(power[0]), power_max_w=float(power[1]), clock=clock, state=caps.get("state") is True,
        frame_shape=tuple(shape) if shape is not None else None,
        frame_formats=tuple(str(f) for f in formats) if isinstance(formats, list) else ("npy",),
        frame_dtype=dtype,
        latencies_s=_numbers(caps.get("latencies_s"), f"{where}: capabilities.latencies_s"),
        heartbeat_s=_number(caps.get("heartbeat_s", 0.0), f"{where}: capabilities.heartbeat_s"),
        timeouts_s=_numbers(caps.get("timeouts_s"), f"{where}: capabilities.timeouts_s", positive=True),
    )


def _number(v, where: str) -> float:
    if not _type_ok(v, "number") or v < 0:
        raise ProtocolError(f"{where} = {_short(v)} is not a number >= 0")
    return float(v)


def _numbers(d, where: str, positive: bool = False) -> dict[str, float]:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ProtocolError(f"{where} must be an object")
    out = {k: _number(v, f"{where}.{k}") for k, v in d.items()}
    if positive and any(v <= 0 for v in out.values()):
        raise ProtocolError(f"{where}: timeouts must be > 0 s")
    return out


def _short(v, n: int = 80) -> str:
    try:
        text = json.dumps(v, default=repr)
    except ValueError:
        text = repr(v)
    return text if len(text) <= n else text[:n - 3] + "..."
