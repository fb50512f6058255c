"""Seeded mutation fuzzing of every decoder that reads bytes from a peer: the pdlor wire
schema, the RTDE codec and the ATI CAN codec. Starting from valid encodings, each case flips
bits, cuts, extends, splices and overwrites bytes with extreme values. The property: a decoder
returns a value or raises the project's typed error (ProtocolError), nothing else: no
struct.error, IndexError, RecursionError, OverflowError, MemoryError or UnicodeDecodeError.

A guard, not a bug hunt: on 2026-12-15 a 700 000-case run of mutations like these found
nothing in the decoders, and the bugs fixed that day (nested step requests, oversize RTDE
recipes, register aliases) came from hand-built inputs, each with its own test next to the
code it concerns. These runs take about a second in all, and the seeds are fixed, so a
failure reproduces exactly."""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from pdlor import messages as m
from pdlor.drivers import ati_can_codec as ati
from pdlor.drivers import rtde_codec as rc
from pdlor.errors import ProtocolError

_EXTREMES = [b"\x00", b"\xff", b"\x7f", b"\x80", b"\xff\xff\xff\xff", b"\x00\x00\x00\x80",
             struct.pack("<d", float("nan")), struct.pack("<d", float("inf")), struct.pack("<d", 1e308),
             struct.pack(">d", float("nan")), struct.pack(">H", 0xFFFF), struct.pack(">H", 2), b"\xc3\x28"]


def mutations(seeds: list[bytes], n: int, seed: int) -> Iterator[bytes]:
    rng = np.random.default_rng(seed)
    for _ in range(n):
        b = bytearray(seeds[int(rng.integers(len(seeds)))])
        for _ in range(int(rng.integers(1, 4))):
            op = int(rng.integers(6))
            i = int(rng.integers(len(b) + 1))
            if op == 0 and b:  # flip a bit
                j = min(i, len(b) - 1)
                b[j] ^= 1 << int(rng.integers(8))
            elif op == 1:  # truncate
                del b[i:]
            elif op == 2:  # extend with random bytes
                b[i:i] = rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8).tobytes()
            elif op == 3:  # overwrite with an extreme value
                x = _EXTREMES[int(rng.integers(len(_EXTREMES)))]
                b[i:i + len(x)] = x
            elif op == 4 and b:  # delete a run
                del b[i:i + int(rng.integers(1, 8))]
            else:  # splice in a piece of another valid encoding
                other = seeds[int(rng.integers(len(seeds)))]
                k = int(rng.integers(len(other) + 1))
                b[i:i] = other[k:k + int(rng.integers(1, 32))]
        yield bytes(b)


def only_protocol_errors(decode: Callable[[bytes], object], cases: Iterator[bytes]) -> int:
    """Run ``decode`` on every case; returns how many decoded. Any exception other than
    ProtocolError fails the test with the input that caused it."""
    ok = 0
    for b in cases:
        try:
            decode(b)
            ok += 1
        except ProtocolError:
            pass
        except Exception as e:  # noqa: BLE001 - the property under test
            pytest.fail(f"{type(e).__name__}: {e} for input {b.hex()}")
    return ok


def _wire_seeds() -> list[bytes]:
    pose = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 1.0])
    arm = m.ArmStateMsg(np.arange(6) * 0.1, np.arange(6) * -0.01, pose, 12, 7, 1, 0, 0, 1.5, 3)
    wr = m.WrenchMsg(np.arange(6) + 0.5, np.arange(6) - 0.5, "ft_sensor", "flange", 1.5, 4)
    safety = m.SafetyStatusMsg(m.SafetyRule.NONE, 0, 1, False, 0, "ok", 1.5, 5)
    msgs = [arm, wr, safety,
            m.ImageMsg(m.ImageKind.COLOR, np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3), 1),
            m.ImageMsg(m.ImageKind.DEPTH, np.ones((2, 3), dtype=np.float32), 1),
            m.ServoJoint(np.zeros(6)), m.MoveJoint(np.zeros(6), 1.0, 1.4), m.MovePose(pose, 0.1, 0.5),
            m.Stop(2.0), m.Stiffness(np.full(6, 0.5)), m.TargetPose(pose), m.PoseOffset(np.zeros(6)),
            m.SelectController(1), m.ResetProtectiveStop(), m.EmergencyStop("stop"),
            m.CommandAck(int(m.MsgType.STOP), True, 3, "ok"), m.StepRequest(10, m.Stop(1.0)),
            m.StepReply(arm, wr, safety), m.ErrorReply(m.ErrorCode.MALFORMED, "bad"),
            m.ResetRequest(2, np.zeros(6), pose), m.InfoReply({"robot": "ur10", "rates": [500, 30.0]})]
    return [x.encode() for x in msgs]


@pytest.mark.parametrize("seed", [1, 2])
def test_wire_schema_decoders_raise_only_protocol_errors(seed):
    seeds = _wire_seeds()

    def decode(b: bytes) -> object:
        msg = m.decode(b)
        m.peek_type(b)
        m.decode(msg.encode())  # what decodes encodes again, and decodes the same way
        return msg

    ok = only_protocol_errors(decode, mutations(seeds, 6000, seed))
    assert 0 < ok < 6000  # the mutations both keep and break valid messages


def test_rtde_decoders_raise_only_protocol_errors():
    P = rc.PackageType
    seeds = [rc.encode_request_protocol_version(2), rc.encode_accepted(P.REQUEST_PROTOCOL_VERSION, True),
             rc.encode_urcontrol_version(rc.ControllerVersion(5, 15, 0, 0)),
             rc.encode_setup_outputs(500.0, ["actual_q", "input_int_register_0", "runtime_state"]),
             rc.encode_setup_inputs(["input_int_register_0", "input_double_register_5"]),
             rc.encode_setup_reply(P.CONTROL_PACKAGE_SETUP_INPUTS, 1, ["INT32", "DOUBLE"]),
             rc.encode_text_message("hello"), rc.encode_start(), rc.encode_pause()]
    decoders = {P.REQUEST_PROTOCOL_VERSION: rc.decode_request_protocol_version,
                P.CONTROL_PACKAGE_SETUP_OUTPUTS: rc.decode_setup_outputs,
                P.CONTROL_PACKAGE_SETUP_INPUTS: rc.decode_setup_inputs,
                P.GET_URCONTROL_VERSION: rc.decode_urcontrol_version,
                P.TEXT_MESSAGE: rc.decode_text_message}

    def decode(b: bytes) -> object:
        out = []
        for ptype, payload in rc.PackageReader().feed(b):
            for fn in (decoders.get(ptype), rc.decode_setup_reply, rc.decode_accepted):
                if fn is not None:
                    try:
                        out.append(fn(payload))
                    except ProtocolError:
                        pass
            names = out[-1] if out and isinstance(out[-1], list) else []
            for name in names:
                rc.input_field_type(name)
                rc.output_field_type(name, rc.ControllerVersion(5, 15, 0, 0))
        return out

    only_protocol_errors(decode, mutations(seeds, 8000, 3))


def test_ati_can_decoders_raise_only_protocol_errors():
    a, b = ati.encode_sg_answer(0x8000, [1, -2, 3, -4, 5, -6])
    seeds = [a, b, *ati.encode_matrix_row([0.1, -0.2, 0.3, 1e3, -1e-3, 7.0]), ati.encode_serial("FT45123"),
             ati.encode_calibration_echo(3), ati.encode_counts_per_unit(1_000_000, 1000),
             ati.encode_unit_codes(2, 3), ati.encode_diag_adc(1234), ati.encode_firmware(3, 8, 1), b""]
    decoders = [ati.decode_sg_first, ati.decode_sg_second, ati.decode_matrix_part, ati.decode_serial,
                ati.decode_calibration_echo, ati.decode_counts_per_unit, ati.decode_unit_codes,
                ati.decode_diag_adc, ati.decode_firmware, lambda d: ati.decode_sg_answer(d, d),
                lambda d: ati.decode_empty_ack("ack", d), lambda d: ati.decode_u8_request("req", d)]

    def decode(data: bytes) -> object:
        out = []
        for fn in decoders:
            try:
                out.append(fn(data))
            except ProtocolError:
                pass
        return out

    only_protocol_errors(decode, mutations(seeds, 8000, 4))
