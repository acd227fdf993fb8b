"""Bus load of the motor traffic, checked before the daemon starts.

Classic CAN base frame (11-bit id) with ``n`` data bytes, counted with the 3-bit interframe space:
SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n + CRC 15 + CRC delimiter 1 + ACK 2 + EOF 7 + IFS 3
= 47 + 8n bits. Bit stuffing covers the 34 + 8n bits from SOF to the CRC; in the worst case it adds
floor((34 + 8n - 1) / 4) bits. An 8-byte frame is therefore 111 bits without stuffing and 135 in the worst
case.

Per tick every motor gets one command and sends one reply (8 bytes each), so a bus carrying m motors
moves 2m frames per tick. The load is bits per tick x control rate / bitrate. Four motors on one
1 Mbit/s bus at 1 kHz: 8 x 111 ... 8 x 135 bits per ms = 89 ... 108 % - refused.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

from ...errors import BeltarmError

COMMAND_BYTES = 8
REPLY_BYTES = 8          # the 8-byte reply variant (with temperature and error code): the longer one
FRAMES_PER_MOTOR = 2     # command + reply


class BusLoadError(BeltarmError):
    """The motor traffic does not fit a bus: the daemon refuses to start."""


def frame_bits(data_bytes: int, worst_case: bool = True) -> int:
    """Bits on the wire of one classic CAN frame with an 11-bit id, interframe space included."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {data_bytes}")
    bits = 47 + 8 * data_bytes
    if worst_case:
        bits += (34 + 8 * data_bytes - 1) // 4
    return bits


CRC15_POLYNOMIAL = 0x4599


def _crc15_table() -> tuple:
    """What eight bit steps of the CRC make of the register's top byte (the byte-wise table)."""
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLYNOMIAL if crc & 0x4000 else crc << 1) & 0x7FFF
        table.append(crc)
    return tuple(table)


_CRC15_TABLE = _crc15_table()


def _crc15(value: int, n_bits: int) -> int:
    """CAN's CRC-15 of the ``n_bits`` low bits of ``value`` (most significant first), a byte at a time (the
    simulated wire counts the stuff bits of every frame it carries: bit by bit that was about 16 us of
    Python per frame). Leading zero bits leave a CRC with a zero start value unchanged, so the bits are
    taken as ``ceil(n_bits / 8)`` whole bytes."""
    crc, table = 0, _CRC15_TABLE
    for byte in value.to_bytes((n_bits + 7) // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ byte) & 0xFF]
    return crc


def stuff_bits(bits: str) -> int:
    """Stuff bits a transmitter inserts into ``bits`` ("0"/"1"): one of the opposite level after every five
    equal bits, the stuff bit counting towards the next five. (Found run by run with ``str.find``: the
    simulated wire counts them for every frame it carries.)"""
    stuffed = 0
    while True:
        zeros, ones = bits.find("00000"), bits.find("11111")
        if zeros < 0 and ones < 0:
            return stuffed
        at = zeros if ones < 0 or 0 <= zeros < ones else ones
        stuffed += 1
        bits = ("1" if bits[at] == "0" else "0") + bits[at + 5:]    # the stuff bit starts what follows


@lru_cache(maxsize=8192)
def stuffed_frame_bits(can_id: int, data: bytes) -> int:
    """Bits on the wire of this classic base frame (11-bit id, data frame), interframe space included: the
    47 + 8n bits of :func:`frame_bits` plus the stuff bits its SOF..CRC content needs (at most
    ``frame_bits(n, True) - frame_bits(n, False)``)."""
    n = len(data)
    if not 0 <= n <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {n}")
    value = ((can_id & 0x7FF) << 7) | n                # SOF 0, id, RTR 0, IDE 0, r0 0, DLC: 19 bits
    value = (value << (8 * n)) | int.from_bytes(data, "big")
    length = 19 + 8 * n
    value = (value << 15) | _crc15(value, length)
    length += 15
    return frame_bits(n, False) + stuff_bits(format(value, f"0{length}b"))


@dataclass(frozen=True)
class BusLoad:
    name: str
    bitrate: int           # bit/s
    motors: tuple          # motor names on this bus
    frames_per_tick: int
    rate_hz: float
    load_nominal: float    # fraction of the bitrate without stuff bits
    load: float            # worst-case fraction (maximal bit stuffing)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["motors"] = list(self.motors)
        return d


def bus_loads(config, rate_hz: float | None = None) -> list[BusLoad]:
    """The load of every configured bus (in config order) at ``rate_hz`` (default: control.rate_hz)."""
    rate = float(rate_hz if rate_hz is not None else config.control.rate_hz)
    out = []
    for name, bus in config.buses.items():
        motors = tuple(m.name for m in config.motors if m.bus == name)
        n = len(motors)
        bits_min = n * (frame_bits(COMMAND_BYTES, False) + frame_bits(REPLY_BYTES, False))
        bits_max = n * (frame_bits(COMMAND_BYTES, True) + frame_bits(REPLY_BYTES, True))
        out.append(BusLoad(name=name, bitrate=bus.bitrate, motors=motors,
                           frames_per_tick=FRAMES_PER_MOTOR * n, rate_hz=rate,
                           load_nominal=bits_min * rate / bus.bitrate, load=bits_max * rate / bus.bitrate))
    return out


def check_bus_load(config, rate_hz: float | None = None) -> list[str]:
    """Raise BusLoadError when a bus's worst-case load exceeds ``can.load_max_fraction``; return warnings
    for buses above ``can.load_warn_fraction``."""
    limits = config.can
    warnings, refused = [], []
    for b in bus_loads(config, rate_hz):
        figures = (f"bus {b.name!r} ({', '.join(b.motors)}; {b.frames_per_tick} frames per tick at "
                   f"{b.rate_hz:g} Hz on {b.bitrate / 1e6:g} Mbit/s) would be loaded "
                   f"{100 * b.load_nominal:.0f}-{100 * b.load:.0f} %")
        if b.load > limits.load_max_fraction:
            refused.append(f"{figures}, above the {100 * limits.load_max_fraction:.0f} % limit")
        elif b.load > limits.load_warn_fraction:
            warnings.append(f"{figures} (worst case above {100 * limits.load_warn_fraction:.0f} %)")
    if refused:
        raise BusLoadError("; ".join(refused) + ". Remedy: put some motors on another bus (motors[].bus), "
                           "lower control.rate_hz, or use CAN FD / a higher bitrate")
    return warnings
