"""pymavlink message objects to and from payloads, for `Link` (the codec's decoders and packers
of the `common` dialect's classes).

Decoded messages are instances of the pymavlink classes (a subclass per class that builds
`_header` on first read and keeps the class-wide constructor attributes on the class), filled
by a generated builder in one dict display instead of pymavlink's constructor chain; packing
uses one generated call of the class's `struct` packer with the argument list pymavlink's
`pack()` passes, without its per-frame header objects. Both are measured in docs/PERFORMANCE.md
("MAVLink link/codec"); tests/unit/firmware_interface/mavlink/test_link_codec.py checks them
against pymavlink for every message of the dialect.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20.common import MAVLink_message as MAVLinkMessage

from firmware_interface.mavlink.codec import HDR_V2, STX_V2, Decoder, mavlink2

__all__ = [
    "CLASS_LEVEL",
    "DecodePlan",
    "PackError",
    "PackPlan",
    "WireHeader",
    "decode_plan",
    "decoder",
    "pack_plan",
]

_HDR_V2 = HDR_V2
_STX_V2 = STX_V2


class PackError(ValueError):
    """A message's field values do not fit its wire format."""


_MAVLINK_MAP: dict[int, type[MAVLinkMessage]] = mavlink2.mavlink_map
# build(t, hd, crc, msgbuf, signed, link_id) -> message, with t the unpacked payload and hd
# the MAVLink 2 header as _HDR_V2 unpacks it (stx, len, incompat, compat, seq, sys, comp, id).
_Builder = Callable[[tuple[Any, ...], tuple[int, ...], int, bytes, bool, Any], MAVLinkMessage]


class WireHeader:
    """`_header` of a decoded message, built on first access from the raw header tuple.

    A non-data descriptor: the first access stores the MAVLink_header in the instance dict,
    which then shadows the descriptor (later reads are plain attribute reads, assignments work
    as on any pymavlink message). Most received messages never have their header read (the
    handlers read payload fields), so the header object is not built for them at all."""

    __slots__ = ("msgid",)

    def __init__(self, msgid: int) -> None:
        self.msgid = msgid

    def __get__(self, m: Any, owner: type | None = None) -> Any:
        if m is None:
            return self
        d = m.__dict__
        hd = d.pop("_wire")
        # compat_flags stays 0 and the id comes from the class, as pymavlink's own decode does.
        h = d["_header"] = mavlink2.MAVLink_header(self.msgid, hd[2], 0, hd[1], hd[4], hd[5], hd[6])
        return h


def _received_class(cls: type[MAVLinkMessage]) -> type[MAVLinkMessage]:
    """A subclass of cls for decoded messages: isinstance, methods, equality and every
    attribute value are pymavlink's. Two differences in where the attributes live, both to
    build each message with fewer dictionary entries: `_header` is built on first access
    (WireHeader), and the attributes pymavlink's constructor sets to the same value for every
    message of the class (the unsigned defaults included) are class attributes here, so they
    read the same and an assignment still lands in the instance."""
    ns: dict[str, Any] = {
        "__reduce_ex__": _reduce_received,
        "_header": WireHeader(int(cls.id)),
        "_payload": None,
        "_fieldnames": cls.fieldnames,
        "_type": cls.msgname,
        "_signed": False,
        "_link_id": None,
        "_instances": None,
        "_instance_field": cls.instance_field,
        "_instance_offset": cls.instance_offset,
    }
    sub = type(cls.__name__, (cls,), ns)
    sub.__module__ = cls.__module__
    sub.__qualname__ = cls.__qualname__
    return sub


def _reduce_received(m: Any, _protocol: object) -> tuple[Any, ...]:
    """Pickle / copy a decoded message as an instance of the pymavlink class itself, with every
    attribute in its dict (the subclass is made at run time, so pickle could not find it)."""
    m._header  # noqa: B018 - builds the header if it was not read yet
    state = {k: getattr(m, k) for k in CLASS_LEVEL}
    state.update(vars(m))
    return (_rebuild_message, (type(m).__base__, state))


def _rebuild_message(cls: type[MAVLinkMessage], state: dict[str, Any]) -> MAVLinkMessage:
    """The unpickling side of _reduce_received: a pymavlink message with exactly state."""
    m = object.__new__(cls)
    m.__dict__.update(state)
    return m


#: Attributes of a decoded message that live on its class (see _received_class).
CLASS_LEVEL = (
    "_payload",
    "_fieldnames",
    "_type",
    "_signed",
    "_link_id",
    "_instances",
    "_instance_field",
    "_instance_offset",
)


class DecodePlan:
    """How one message id is decoded: CRC extra, payload size, unpacker and a builder.

    `build(t, hd, crc, msgbuf, signed, link_id)` returns the message object for the unpacked
    payload tuple t, with the wire header hd. It is generated per class and fills the instance
    dictionary in one dict display instead of running pymavlink's constructor chain (message
    __init__, base __init__, header __init__, then the wire fields one by one): the companion
    decodes five telemetry messages per control step. The object is an instance of a subclass
    of the pymavlink class (`_received_class`) that builds `_header` on first access; after
    that its attributes are the constructor's, one for one. `_fast_builder` checks exactly that
    on probe payloads when the plan is made and falls back to the constructor for any class
    where it does not hold (tests/unit/firmware_interface/mavlink/test_link_codec.py checks
    every class of the dialect)."""

    __slots__ = (
        "build",
        "cls",
        "crc_extra",
        "fields",
        "simple",
        "size",
        "unpack",
        "unpack_from",
        "zeros",
    )

    def __init__(self, cls: type[MAVLinkMessage]) -> None:
        self.cls = cls
        self.crc_extra = bytes([cls.crc_extra])
        self.unpack = cls.unpacker.unpack
        self.unpack_from = cls.unpacker.unpack_from
        self.size = cls.unpacker.size
        self.zeros = bytes(self.size)
        lengths = list(cls.lengths)
        orders = list(cls.orders)
        char_fields = {
            name
            for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True)
            if ftype == "char"
        }
        # For constructor argument i (fieldnames order): its first index in the unpacked tuple,
        # its item count, and whether it is a string (pymavlink strips trailing NULs).
        spec: list[tuple[int, int, bool]] = []
        for i, order in enumerate(orders):
            tip = sum(lengths[:order])
            spec.append((tip, lengths[order], cls.fieldnames[i] in char_fields))
        self.fields = tuple(spec)
        self.simple = orders == list(range(len(orders))) and all(
            length == 1 and not is_str for _, length, is_str in spec
        )
        slow = self._ctor_builder()
        self.build = self._fast_builder(slow) or slow

    def decode(
        self,
        buf: bytes,
        i: int,
        hlen: int,
        mlen: int,
        total: int,
        hd: tuple[int, ...],
        crc: int,
        signed: bool,
        link_id: Any,
    ) -> MAVLinkMessage:
        """The message of the frame buf[i : i + total] (the codec's DecodeFn)."""
        if mlen < self.size:  # MAVLink 2 trailing-zero truncation (v1: no extensions)
            t = self.unpack(buf[i + hlen : i + hlen + mlen].ljust(self.size, b"\x00"))
        else:  # whole (or longer than this dialect knows): unpack in place, no copy
            t = self.unpack_from(buf, i + hlen)
        return self.build(
            t, hd, crc, buf if total == len(buf) else buf[i : i + total], signed, link_id
        )

    def _args(self) -> list[str]:
        """Constructor arguments (fieldnames order) as expressions of the unpacked tuple t."""
        args = []
        for tip, length, is_str in self.fields:
            if length == 1:
                args.append(f"t[{tip}].rstrip(b'\\x00')" if is_str else f"t[{tip}]")
            else:
                args.append(f"list(t[{tip}:{tip + length}])")
        return args

    def _ctor_builder(self) -> _Builder:
        """The always-correct builder: pymavlink's constructor, then the wire fields."""
        namespace: dict[str, Any] = {"cls": self.cls}
        # Source built only from integers and the fixed text here (no external input).
        exec(
            "def build(t, hd, crc, msgbuf, signed, link_id):\n"
            f"    m = cls({', '.join(self._args())})\n"
            "    h = m._header\n"
            "    h.incompat_flags = hd[2]\n"
            "    h.mlen = hd[1]\n"
            "    h.seq = hd[4]\n"
            "    h.srcSystem = hd[5]\n"
            "    h.srcComponent = hd[6]\n"
            "    m._crc = crc\n"
            "    if signed:\n"
            "        m._signed = True\n"
            "        m._link_id = link_id\n"
            "    m._msgbuf = msgbuf\n"
            "    return m\n",
            namespace,
        )
        build: _Builder = namespace["build"]
        return build

    # Pays: every parse stays at 2x pymavlink or more (NAMED_VALUE_FLOAT 2.4x; 2.0x without).
    def _fast_builder(self, slow: _Builder) -> _Builder | None:
        cls = self.cls
        # The constructor's per-message attributes (the rest are class attributes of
        # _received_class), then one per field; strings keep their raw bytes in _<name>_raw
        # and a NUL-cut ASCII str in <name>, as pymavlink's __init__ does.
        items = ["'_wire': hd", "'_msgbuf': msgbuf", "'_crc': crc"]
        for k, (name, arg, (_, length, is_str)) in enumerate(
            zip(cls.fieldnames, self._args(), self.fields, strict=True)
        ):
            if not name.isidentifier():  # pragma: no cover - generated names always are
                return None
            if is_str and length == 1:
                items.append(f"'_{name}_raw': (s{k} := {arg})")
                items.append(f"'{name}': s{k}.split(b'\\x00', 1)[0].decode('ascii', 'replace')")
            else:
                items.append(f"'{name}': {arg}")
        namespace: dict[str, Any] = {"new": object.__new__, "cls": _received_class(cls)}
        # Source built only from the generated class's field names (checked identifiers) and
        # integers: no external input.
        exec(
            "def build(t, hd, crc, msgbuf, signed, link_id):\n"
            "    m = new(cls)\n"
            f"    m.__dict__ = {{{', '.join(items)}}}\n"
            "    if signed:\n"
            "        m._signed = True\n"
            "        m._link_id = link_id\n"
            "    return m\n",
            namespace,
        )
        fast: _Builder = namespace["build"]
        # Probe payloads: all 0x41 ('A' strings, finite floats) and all zero (empty strings).
        for fill in (b"\x41", b"\x00"):
            t = self.unpack(fill * self.size)
            for signed, link_id in ((False, None), (True, 7)):
                hd = (_STX_V2, 20, int(signed), 0, 3, 1, 2, 0, 0)
                try:
                    a = fast(t, hd, 0x1234, b"probe", signed, link_id)
                    b = slow(t, hd, 0x1234, b"probe", signed, link_id)
                    if not _same_message(a, b):
                        return None
                except Exception:
                    return None
        return fast


def _same_message(a: MAVLinkMessage, b: MAVLinkMessage) -> bool:
    """a (fast builder) reads as b (constructor) attribute for attribute, header included."""
    if vars(a._header) != vars(b._header):
        return False
    va, vb = vars(a), vars(b)
    if not va.keys() <= vb.keys() or not vb.keys() <= va.keys() | set(CLASS_LEVEL):
        return False
    return all(k == "_header" or getattr(a, k) == v for k, v in vb.items())


# Pays: one generated packer call per message instead of pymavlink's pack() (docs/PERFORMANCE.md).
class PackPlan:
    __slots__ = ("crc_extra", "id_hi", "id_lo", "msgid", "pack_fields", "size")

    def __init__(self, msg: MAVLinkMessage) -> None:
        cls = type(msg)
        self.msgid = int(cls.id)
        self.id_lo = self.msgid & 0xFFFF  # the header's id as _HDR9 packs it
        self.id_hi = self.msgid >> 16
        self.crc_extra = bytes([cls.crc_extra])
        self.size = cls.unpacker.size
        ftype = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        args: list[str] = []
        for name, alen in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
            if not name.isidentifier():  # pragma: no cover - generated names always are
                raise PackError(f"{cls.msgname}: unexpected field name {name!r}")
            if ftype[name] == "char" and alen > 0 and hasattr(msg, f"_{name}_raw"):
                # pymavlink keeps the raw bytes of strings in _<name>_raw and packs those.
                args.append(f"m._{name}_raw")
            elif alen >= 16 and ftype[name] != "char":
                # The first alen elements, as pymavlink's pack takes them one by one (a short
                # array is an error: struct.error for the argument count, raised as PackError).
                # One slice beats alen subscripts from about 16 elements (a star call costs).
                args.append(f"*m.{name}[:{alen}]")
            elif alen > 0 and ftype[name] != "char":
                # Element by element, as pymavlink's pack does (a short array is an error).
                args.extend(f"m.{name}[{k}]" for k in range(alen))
            else:
                args.append(f"m.{name}")
        namespace: dict[str, Any] = {"pack": cls.unpacker.pack}
        # Source built only from the generated class's field names (checked identifiers above):
        # the same argument list pymavlink's own pack() passes, without its per-frame objects.
        exec(f"def pack_fields(m):\n    return pack({', '.join(args)})\n", namespace)
        self.pack_fields: Callable[[MAVLinkMessage], bytes] = namespace["pack_fields"]

    def payload(self, msg: MAVLinkMessage) -> bytes:
        try:
            return self.pack_fields(msg)
        except (struct.error, IndexError, TypeError, AttributeError) as exc:
            raise PackError(f"{msg.get_type()}: cannot pack field values: {exc}") from exc


DECODE_PLANS: dict[int, DecodePlan] = {}
PACK_PLANS: dict[type, PackPlan] = {}


def decode_plan(msgid: int) -> DecodePlan | None:
    plan = DECODE_PLANS.get(msgid)
    if plan is None:
        cls = _MAVLINK_MAP.get(msgid)
        if cls is None:
            return None
        plan = DECODE_PLANS[msgid] = DecodePlan(cls)
    return plan


def decoder(msgid: int) -> Decoder | None:
    """The codec's Decoder of msgid that delivers pymavlink message objects."""
    plan = decode_plan(msgid)
    return None if plan is None else (plan.crc_extra, plan.decode)


def pack_plan(msg: MAVLinkMessage) -> PackPlan:
    cls = type(msg)
    plan = PACK_PLANS.get(cls)
    if plan is None:
        plan = PACK_PLANS[cls] = PackPlan(msg)
    return plan
