"""Precompiled signal extraction from CAN payloads (pure), equivalent to cantools' decode with
``decode_choices=False, scaling=True`` for plain (non-multiplexed) messages.

cantools decodes every signal of a message through a generic bit-packing layer; the OBU needs a handful of signals
from a handful of messages ~900 times a second. :func:`compile_decoder` turns the cantools signal definitions (start
bit, length, byte order, signedness, float, scale, offset) into shift-and-mask steps on the payload read as one
integer. ``tests/obu/test_can_fastdecode.py`` checks it against cantools on every frame of the real RAV4 log.

Bit numbering is the DBC's: little-endian (Intel) signals start at their LSB, bit ``b`` being bit ``b % 8`` of
byte ``b // 8``; big-endian (Motorola) signals start at their MSB in that same "sawtooth" numbering.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any

from obu.sample import MotionSample

Decoder = Callable[[bytes | bytearray], dict[str, float]]


class UnsupportedSignal(ValueError):
    """The message or signal cannot be precompiled (multiplexed message, odd float size); use cantools."""


def signal_layout(sig: Any, length_bytes: int) -> tuple[bool, int, int]:
    """Where a cantools signal sits in a ``length_bytes`` payload: (big_endian, shift, float_bits).

    ``shift`` is the bit position of the signal's least significant bit in the payload read as one integer (big- or
    little-endian as the signal is); ``float_bits`` is 32 or 64 for IEEE floats, else 0. Raises
    :class:`UnsupportedSignal` for bits outside the payload or odd float sizes. The sim's encoder uses it too.
    """
    big = sig.byte_order == "big_endian"
    if big:
        msb_pos = (length_bytes - 1 - sig.start // 8) * 8 + sig.start % 8
        shift = msb_pos - sig.length + 1
    else:
        shift = sig.start
    if shift < 0 or shift + sig.length > 8 * length_bytes:
        raise UnsupportedSignal(f"signal {sig.name}: bits outside a {length_bytes}-byte payload")
    float_bits = 0
    if sig.is_float:
        if sig.length not in (32, 64):
            raise UnsupportedSignal(f"signal {sig.name}: float of {sig.length} bits")
        float_bits = sig.length
    return big, shift, float_bits


def _signal_step(sig: Any, length_bytes: int) -> tuple[str, bool, int, int, int, bool, int, float, float]:
    """(name, big_endian, shift, mask, sign_bit, is_signed, float_bits, scale, offset) of one cantools signal."""
    big, shift, float_bits = signal_layout(sig, length_bytes)
    conv = sig.conversion
    return (
        sig.name,
        big,
        shift,
        (1 << sig.length) - 1,
        1 << (sig.length - 1),
        bool(sig.is_signed),
        float_bits,
        conv.scale,
        conv.offset,
    )


def extraction_source(
    message: Any, signal_names: Sequence[str], var_names: Sequence[str], *, data: str = "data", prefix: str = "_fd",
    signed_zero: bool = True,
) -> tuple[list[str], dict[str, Any]]:
    """Python statements that set each ``var_names[i]`` to the scaled value of signal ``signal_names[i]`` of the
    payload held in the variable ``data``, and the constants they read (names starting with ``prefix``).

    The statements compute exactly what cantools' decode does for these signals (``raw * scale + offset``, the same
    Python numbers: an integer scale and offset give an integer); they use the local names ``_vb``, ``_vl`` and
    ``_r``. The payload must be exactly ``message.length`` bytes. Raises UnsupportedSignal for multiplexed messages
    and unusual float sizes, and KeyError for an unknown signal name.

    ``signed_zero=False``: an offset of 0 is not added, nor an integer scale of 1 multiplied (the same values, but a
    zero may come out as -0.0 where cantools gives 0.0): for a caller that only adds the values to 0.0, compares
    them, tests their truth or takes their ``int``, for which -0.0 is 0.0.
    """
    if message.is_multiplexed():
        raise UnsupportedSignal(f"message {message.name} is multiplexed")
    steps = [_signal_step(message.get_signal_by_name(n), message.length) for n in signal_names]
    env: dict[str, Any] = {f"{prefix}_unpack32": struct.Struct(">f").unpack,
                           f"{prefix}_unpack64": struct.Struct(">d").unpack}
    lines: list[str] = []
    if any(step[1] for step in steps):
        lines.append(f"_vb = int.from_bytes({data}, 'big')")
    if any(not step[1] for step in steps):
        lines.append(f"_vl = int.from_bytes({data}, 'little')")
    for i, ((_, big, shift, mask, sign_bit, signed, float_bits, scale, offset), var) in enumerate(
        zip(steps, var_names, strict=True)
    ):
        scale_name, offset_name = f"{prefix}_scale{i}", f"{prefix}_offset{i}"
        env[scale_name], env[offset_name] = scale, offset
        raw = f"(({'_vb' if big else '_vl'} >> {shift}) & {mask})"
        if float_bits:
            unpack = f"{prefix}_unpack{float_bits}"
            value = f"{unpack}({raw}.to_bytes({float_bits // 8}, 'big'))[0]"
            lines.append(f"{var} = {value} * {scale_name} + {offset_name}")
            continue
        scaled = f" * {scale_name} + {offset_name}"
        if not signed_zero and type(offset) in (int, float) and offset == 0:
            scaled = "" if type(scale) is int and scale == 1 else f" * {scale_name}"
        if signed:
            lines.append(f"_r = {raw}")
            lines.append(f"if _r & {sign_bit}:")
            lines.append(f"    _r -= {mask + 1}")
            lines.append(f"{var} = _r{scaled}")
        else:
            lines.append(f"{var} = {raw}{scaled}")
    return lines, env


def compile_decoder(message: Any, signal_names: Sequence[str] | None = None) -> Decoder:
    """A function ``payload -> {signal: scaled value}`` for the named signals (default all) of a cantools Message.

    The payload must be exactly ``message.length`` bytes (the caller checks the DLC). Raises UnsupportedSignal for
    multiplexed messages and unusual float sizes, and KeyError for an unknown signal name. The function is generated
    from :func:`extraction_source`, the statements :class:`obu.can.decoder.FrameDecoder` compiles into its plans.
    """
    if message.is_multiplexed():
        raise UnsupportedSignal(f"message {message.name} is multiplexed")
    names = [s.name for s in message.signals] if signal_names is None else list(signal_names)
    var_names = [f"v{i}" for i in range(len(names))]
    lines, env = extraction_source(message, names, var_names)
    env["_names"] = tuple(names)
    body = "\n".join("    " + line for line in lines)
    items = ", ".join(f"_names[{i}]: {v}" for i, v in enumerate(var_names))
    src = f"def decode(data):\n{body}\n    return {{{items}}}\n"
    exec(compile(src, f"<fastdecode {message.name}>", "exec"), env)  # source built from numbers and our own names only
    decode: Decoder = env["decode"]
    return decode


def finite_sum(message: Any, signal_names: Sequence[str]) -> bool:
    """Whether the sum of these signals' scaled values is finite for every payload: integer (not IEEE float)
    signals whose scale and offset are plain finite numbers, the largest sum far below the float range."""
    bound = 0.0
    for name in signal_names:
        sig = message.get_signal_by_name(name)
        scale, offset = sig.conversion.scale, sig.conversion.offset
        if sig.is_float or type(scale) not in (int, float) or type(offset) not in (int, float) or sig.length > 64:
            return False
        bound += 2.0 ** sig.length * abs(scale) + abs(offset)
    return bound < 1e300


def motion_sample_twin(fields: tuple[str, ...]) -> type | None:
    """A plain class with :class:`obu.sample.MotionSample`'s slots, or None when one cannot stand in for it:
    :class:`obu.can.decoder.FrameDecoder`'s handlers set a twin's slots and then make it a MotionSample
    (``__class__``), where the frozen dataclass's ``__init__`` sets each field through ``object.__setattr__`` (five
    times the cost of the whole rest of a sample). Only for a MotionSample whose ``__init__`` does nothing but set
    its ``fields`` (no ``__post_init__``, its slots its fields, in their order)."""
    if hasattr(MotionSample, "__post_init__") or tuple(MotionSample.__slots__) != fields:
        return None
    twin = type("_MotionSampleTwin", (), {"__slots__": fields})
    try:
        probe: Any = object.__new__(twin)
        probe.__class__ = MotionSample
    except TypeError:  # an incompatible layout
        return None
    return twin
