"""SCIP 2.0 codec: known answers from hardware.md section 3, property tests, hostile bytes."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marted.drivers.hokuyo.codec import (
    TIMESTAMP_MODULUS,
    ChecksumError,
    Command,
    EncodingError,
    FramingError,
    ScipError,
    ScipStatusError,
    decode_int,
    decode_values,
    encode_command,
    encode_data_lines,
    encode_int,
    encode_values,
    gd_params,
    join_data_lines,
    md_params,
    parse_command,
    sum_char,
)
from marted.drivers.hokuyo.replies import (
    ReplyFramer,
    check_status,
    encode_info_lines,
    encode_reply,
    parse_info,
    parse_reply,
)
from marted.drivers.hokuyo.scans import (
    decode_multi_echo,
    decode_scan,
    distances_to_ranges,
    encode_multi_echo,
    encode_scan_data,
)
from marted.drivers.hokuyo.timesync import (
    SensorTimeMapper,
    TimestampUnwrapper,
    TimeSync,
    estimate_time_offset,
)
from marted.errors import ProtocolError
from marted.messages import RangeCode

PP_REPLY = (b"PP\n00P\nMODL:UTM-30LX-EW;I\nDMIN:23;7\nDMAX:60000;J\nARES:1440;^\nAMIN:0;?\n"
            b"AMAX:1080;Z\nAFRT:540;0\nSCAN:2400;U\n\n")
MD_EXAMPLE_DATA = b"MD0540054200000\n99b\n0N90W\n0?X0?Y1Dh\\\n\n"


# -- known answers -----------------------------------------------------------------------------


@pytest.mark.parametrize(("value", "width", "chars"), [(1234, 2, b"CB"), (5432, 3, b"1Dh"),
                                                       (16_000_000, 4, b"m2@0"), (123456, 4, b"0N90"),
                                                       (1000, 3, b"0?X"), (0, 3, b"000")])
def test_known_encodings(value: int, width: int, chars: bytes) -> None:
    assert encode_int(value, width) == chars
    assert decode_int(chars) == value


def test_sum_chars_of_status_lines() -> None:
    assert chr(sum_char(b"00")) == "P"
    assert chr(sum_char(b"99")) == "b"
    assert chr(sum_char(b"0E")) == "e"
    assert chr(sum_char(b"10")) == "Q"


def test_pp_reply_of_a_real_sensor_parses_and_reencodes_byte_for_byte() -> None:
    reply = parse_reply(PP_REPLY)
    assert reply.echo == b"PP" and reply.status == "00"
    info = parse_info(reply)
    assert info == {"MODL": "UTM-30LX-EW", "DMIN": "23", "DMAX": "60000", "ARES": "1440", "AMIN": "0",
                    "AMAX": "1080", "AFRT": "540", "SCAN": "2400"}
    assert encode_reply(b"PP", "00", encode_info_lines(info.items())) == PP_REPLY


def test_md_example_reply_decodes_to_its_three_steps() -> None:
    data = decode_scan(parse_reply(MD_EXAMPLE_DATA))
    assert data.timestamp_ms == 123456
    assert data.values.tolist() == [1000, 1001, 5432]
    r = data.request
    assert (r.code, r.first_step, r.last_step, r.cluster, r.skip, r.scans) == ("MD", 540, 542, 0, 0, 0)


def test_md_example_bytes_are_reproduced_by_the_encoder() -> None:
    assert encode_command("MD", md_params(540, 542, 0, 0, 1)) == b"MD0540054200001\n"
    payload = encode_values([1000, 1001, 5432], 3)
    assert encode_reply(b"MD0540054200000", "99", encode_scan_data(123456, payload)) == MD_EXAMPLE_DATA
    assert encode_reply(b"MD0540054200001", "00") == b"MD0540054200001\n00P\n\n"


def test_tm1_example() -> None:
    reply = parse_reply(b"TM1\n00P\n0N90W\n\n")
    (line,) = reply.lines()
    assert decode_int(line[:-1]) == 123456


def test_full_scan_is_50_full_lines_and_one_of_43() -> None:
    rng = np.random.default_rng(1)
    mm = rng.integers(0, 1 << 18, size=1081)
    payload = encode_values(mm, 3)
    assert len(payload) == 3243
    block = encode_data_lines(payload)
    lines = block.split(b"\n")[:-1]
    assert [len(x) for x in lines] == [65] * 50 + [44]
    # 64 is not a multiple of 3: values straddle the line ends and still come back whole.
    assert decode_values(join_data_lines(block), 3).tolist() == mm.tolist()


def test_bad_sum_char_raises_checksum_error_naming_the_line() -> None:
    raw = bytearray(MD_EXAMPLE_DATA)
    raw[raw.index(b"\\")] = ord("]")
    with pytest.raises(ChecksumError, match=r"bad sum char '\]' \(expected '\\\\'\)"):
        decode_scan(parse_reply(bytes(raw)))
    with pytest.raises(ChecksumError):
        parse_reply(b"PP\n00Q\n\n")
    with pytest.raises(ChecksumError):
        parse_info(parse_reply(PP_REPLY.replace(b"DMIN:23;7", b"DMIN:24;7")))


def test_bad_chars_and_values_raise_encoding_error() -> None:
    with pytest.raises(EncodingError, match=r"outside the SCIP alphabet"):
        decode_int(b"0/0")
    with pytest.raises(EncodingError, match=r"does not fit 2 chars"):
        encode_int(4096, 2)
    with pytest.raises(EncodingError, match=r"does not fit 3 chars"):
        encode_values([1 << 18], 3)
    with pytest.raises(EncodingError):
        decode_values(b"0?X0\x7f0", 3)


def test_truncated_and_malformed_replies_raise_framing_error() -> None:
    with pytest.raises(FramingError, match="two LFs"):
        parse_reply(MD_EXAMPLE_DATA[:-1])
    with pytest.raises(FramingError, match="status line"):
        parse_reply(b"PP\n\n")
    # One value short: the line is consistent but the reply is not.
    short = encode_reply(b"MD0540054200000", "99", encode_scan_data(1, encode_values([1000, 1001], 3)))
    with pytest.raises(FramingError, match=r"expected 3 values"):
        decode_scan(parse_reply(short))
    with pytest.raises(FramingError, match="not a scan command"):
        decode_scan(parse_reply(b"XX0540054200000\n99b\n0N90W\n\n"))
    with pytest.raises(FramingError, match="longer than 64"):
        join_data_lines(b"0" * 65 + bytes([sum_char(b"0" * 65)]) + b"\n")


def test_error_status_raises_status_error() -> None:
    reply = parse_reply(b"XX\n0Ee\n\n")
    with pytest.raises(ScipStatusError, match=r"'XX' refused with status '0E' \(undefined command\)"):
        check_status(reply)
    with pytest.raises(ScipStatusError, match="denied"):
        decode_scan(parse_reply(b"GD0000108000\n10Q\n\n"))
    assert issubclass(ScipStatusError, ScipError) and issubclass(ScipError, ProtocolError)


def test_multi_echo_known_answer_and_line_cutting() -> None:
    payload = encode_multi_echo([(1000,), (1001, 2000), (5432,)], 3)
    assert payload == b"0?X0?Y&0O@1Dh"
    raw = encode_reply(b"ND0540054200000", "99", encode_scan_data(123456, payload))
    data = decode_scan(parse_reply(raw))
    assert data.echoes == ((1000,), (1001, 2000), (5432,))
    assert data.values.tolist() == [1000, 1001, 5432]
    # '&' counts toward the 64-char line length and the sum.
    steps = [(1000 + i, 2000 + i, 3000 + i) for i in range(30)]
    long_payload = encode_multi_echo(steps, 3)
    block = encode_data_lines(long_payload)
    first = block.split(b"\n")[0]
    assert len(first) == 65 and first[:64].count(b"&") > 0 and first[64] == sum_char(first[:64])
    assert decode_multi_echo(join_data_lines(block).tobytes(), 3) == tuple(steps)
    with pytest.raises(FramingError, match="before the first echo"):
        decode_multi_echo(b"&0?X", 3)


def test_error_codes_below_dmin_are_invalid_ranges() -> None:
    values = np.array([0, 1, 2, 3, 4, 5, 6, 22, 23, 1000, 60000])
    ranges_m, codes = distances_to_ranges(values)
    assert codes.tolist() == [RangeCode.OTHER, 1, 2, 3, 4, 5, RangeCode.OTHER, RangeCode.OTHER, 0, 0, 0]
    assert np.isnan(ranges_m[:8]).all()
    np.testing.assert_allclose(ranges_m[8:], [0.023, 1.0, 60.0])


def test_commands_encode_and_parse() -> None:
    assert encode_command("BM") == b"BM\n"
    assert encode_command("TM", "1", tag="sync") == b"TM1;sync\n"
    assert parse_command(b"MD0000108000000\r\n") == Command("MD", "0000108000000")
    assert parse_command(b"VV;abc\r") == Command("VV", "", "abc")
    with pytest.raises(EncodingError, match="longer than 16"):
        encode_command("VV", tag="x" * 17)
    with pytest.raises(EncodingError, match="two capital letters"):
        encode_command("md")
    with pytest.raises(EncodingError, match=r"skip must be in 0\.\.9"):
        md_params(0, 1080, 0, 10, 0)
    with pytest.raises(EncodingError, match="longer than 16"):
        parse_command(b"VV;" + b"y" * 17 + b"\n")


def test_framer_splits_replies_and_resyncs_after_garbage() -> None:
    framer = ReplyFramer(max_reply_bytes=256)
    stream = PP_REPLY + b"\n" + MD_EXAMPLE_DATA
    items = [framer.feed(stream[i:i + 7]) for i in range(0, len(stream), 7)]
    flat = [x for chunk in items for x in chunk]
    assert flat == [PP_REPLY, MD_EXAMPLE_DATA]
    out = framer.feed(b"x" * 300)
    assert len(out) == 1 and isinstance(out[0], FramingError) and framer.pending_bytes == 0
    assert framer.feed(b"zz" + MD_EXAMPLE_DATA)[0] == b"zz" + MD_EXAMPLE_DATA  # glued: echo is wrong
    assert framer.feed(MD_EXAMPLE_DATA) == [MD_EXAMPLE_DATA]


def test_timestamp_unwrap_across_the_24_bit_wrap() -> None:
    start = TIMESTAMP_MODULUS - 60
    u = TimestampUnwrapper(start)
    raw = [(start + 25 * k) % TIMESTAMP_MODULUS for k in range(1, 8)]
    assert [u.unwrap(r) for r in raw] == [start + 25 * k for k in range(1, 8)]
    assert u.unwrap(raw[-1] - 10) == start + 25 * 7 - 10  # a small step back stays a step back
    with pytest.raises(EncodingError):
        u.unwrap(TIMESTAMP_MODULUS)


def test_time_offset_estimate_against_a_simulated_sensor_clock() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        true_offset_s = rng.uniform(0, 5000)  # host_s = offset + sensor_ms / 1000
        samples = []
        host_s = true_offset_s + rng.uniform(0, 1000)
        for _ in range(5):
            up_s, down_s = rng.exponential(0.002, size=2) + 1e-4
            read_s = host_s + up_s
            sensor_ms = int(np.floor((read_s - true_offset_s) * 1000.0))  # the counter truncates
            samples.append((host_s, sensor_ms, read_s + down_s))
            host_s = read_s + down_s + 0.001
        sync = estimate_time_offset(samples)
        assert abs(sync.offset_s - true_offset_s) <= 0.5 * sync.round_trip_s + 0.0006
        assert abs(sync.offset_s - true_offset_s) <= sync.bound_s + 1e-12  # the intersection holds the truth
    with pytest.raises(EncodingError):
        estimate_time_offset([])


def _drifting_run(skew_ppm: float, minutes: float, seed: int) -> tuple[float, float]:
    """Worst |mapped - true| over a run with a drifting sensor, with the mapper and offset-only."""
    rng = np.random.default_rng(seed)
    start_ms = TIMESTAMP_MODULUS - 30_000  # wraps 30 s in
    offset_s = -start_ms * 1e-3  # host_s = offset + counter / 1000 at t = 0, synced exactly
    mapper = SensorTimeMapper(TimeSync(offset_s=offset_s, sensor_ms=start_ms, round_trip_s=0.0, samples=1))
    fixed = SensorTimeMapper(TimeSync(offset_s=offset_s, sensor_ms=start_ms, round_trip_s=0.0, samples=1),
                             window_scans=10**9)
    worst = worst_fixed = 0.0
    for k in range(int(minutes * 60 / 0.025)):
        t_s = 0.025 * k + 0.0005  # the stamp latched at step 0 (counter truncates)
        raw = (start_ms + int(np.floor(t_s * (1.0 + skew_ppm * 1e-6) * 1000.0))) % TIMESTAMP_MODULUS
        arrival_s = t_s + 0.019 + rng.exponential(0.002)  # 3/4 of a turn, then the network
        worst = max(worst, abs(mapper.to_host_s(raw, arrival_s) - t_s))
        worst_fixed = max(worst_fixed, abs(fixed.to_host_s(raw, arrival_s) - t_s))
    return worst, worst_fixed


@pytest.mark.parametrize("skew_ppm", [-50.0, 50.0])
def test_time_mapper_follows_a_drifting_sensor_clock_across_the_wrap(skew_ppm: float) -> None:
    worst, worst_fixed = _drifting_run(skew_ppm, minutes=10.0, seed=3)
    assert worst_fixed > 0.015  # 50 ppm over 10 minutes, offset-only (clamped by the arrival when fast)
    assert worst < 0.002


def test_time_mapper_never_stamps_a_scan_after_its_arrival() -> None:
    mapper = SensorTimeMapper(TimeSync(offset_s=10.0, sensor_ms=0, round_trip_s=0.0, samples=1))
    assert mapper.to_host_s(1000, arrival_s=10.9) == 10.9  # the sync was 0.1 s off
    assert mapper.corrections == 1
    # The offset is now the latest the arrival allows for sensor time 1000 ms (not 1000.5): the
    # next stamp maps to 25 ms later plus the half ms of its truncation.
    assert mapper.to_host_s(1025, arrival_s=10.95) == pytest.approx(10.9255)


# -- properties --------------------------------------------------------------------------------


@given(st.integers(2, 4).flatmap(lambda w: st.tuples(st.just(w), st.integers(0, (1 << (6 * w)) - 1))))
def test_int_roundtrip(wv: tuple[int, int]) -> None:
    width, value = wv
    chars = encode_int(value, width)
    assert len(chars) == width and all(0x30 <= c <= 0x6F for c in chars)
    assert decode_int(chars) == value


@given(st.sampled_from([2, 3]).flatmap(
    lambda w: st.tuples(st.just(w), st.lists(st.integers(0, (1 << (6 * w)) - 1), max_size=1200))))
def test_values_roundtrip_through_data_lines(wv: tuple[int, list[int]]) -> None:
    width, values = wv
    block = encode_data_lines(encode_values(values, width))
    assert decode_values(join_data_lines(block), width).tolist() == values


@given(st.lists(st.lists(st.integers(0, (1 << 18) - 1), min_size=1, max_size=3), min_size=1, max_size=300),
       st.integers(0, TIMESTAMP_MODULUS - 1))
def test_multi_echo_scan_roundtrip(steps: list[list[int]], stamp: int) -> None:
    echo = ("ND" + md_params(0, len(steps) - 1)).encode()
    raw = encode_reply(echo, "99", encode_scan_data(stamp, encode_multi_echo(steps, 3)))
    data = decode_scan(parse_reply(raw))
    assert data.timestamp_ms == stamp
    assert data.echoes == tuple(tuple(s) for s in steps)


@given(st.lists(st.lists(st.tuples(st.integers(0, (1 << 18) - 1), st.integers(0, (1 << 18) - 1)),
                         min_size=1, max_size=3), min_size=1, max_size=200),
       st.sampled_from(["HE", "NE"]))
def test_multi_echo_intensity_scan_roundtrip(steps: list[list[tuple[int, int]]], code: str) -> None:
    params = md_params(0, len(steps) - 1) if code == "NE" else gd_params(0, len(steps) - 1)
    flat = [[v for echo in step for v in echo] for step in steps]
    raw = encode_reply((code + params).encode(), "99" if code == "NE" else "00",
                       encode_scan_data(7, encode_multi_echo(flat, 3, 2)))
    data = decode_scan(parse_reply(raw))
    assert data.echoes == tuple(tuple(d for d, _ in s) for s in steps)
    assert data.echo_intensities == tuple(tuple(i for _, i in s) for s in steps)
    assert data.values.tolist() == [s[0][0] for s in steps]
    assert data.intensities is not None and data.intensities.tolist() == [s[0][1] for s in steps]


def test_intensity_scans_known_answer() -> None:
    # GE: distance then intensity, 3 chars each: 1000 mm "0?X" at 2000 "0O@", 5432 mm "1Dh" at 3 "003".
    raw = b"GE0540054100\n00P\n0N90W\n0?X0O@1Dh003" + bytes([sum_char(b"0?X0O@1Dh003")]) + b"\n\n"
    data = decode_scan(parse_reply(raw))
    assert data.values.tolist() == [1000, 5432] and data.intensities is not None
    assert data.intensities.tolist() == [2000, 3] and data.echoes is None
    # HE: an extra echo is '&' + distance + intensity.
    payload = b"0?X0O@&1Dh003"
    assert encode_multi_echo([[1000, 2000, 5432, 3]], 3, 2) == payload
    assert decode_multi_echo(payload, 3, 2) == ((1000, 2000, 5432, 3),)
    with pytest.raises(EncodingError, match="whole echoes"):
        encode_multi_echo([[1000, 2000, 5432]], 3, 2)
    with pytest.raises(FramingError, match="inside an echo"):
        decode_multi_echo(b"0?X0O@&1Dh", 3, 2)
    # One value short of the step count: GE needs 2 values a step.
    short = encode_reply(b"GE0540054100", "00", encode_scan_data(1, b"0?X0O@1Dh"))
    with pytest.raises(FramingError, match=r"expected 4 values \(12 chars\), got 9 chars"):
        decode_scan(parse_reply(short))


def test_more_than_three_echoes_is_a_framing_error() -> None:
    raw = encode_reply(b"HD0000000000", "00", encode_scan_data(1, encode_multi_echo([[100, 200, 300, 400]], 3)))
    with pytest.raises(FramingError, match="more than 3 echoes"):
        decode_scan(parse_reply(raw))


def test_two_char_scans_decode() -> None:
    raw = encode_reply(b"MS0540054100000", "99", encode_scan_data(123456, b"?X?Y"))
    data = decode_scan(parse_reply(raw))
    assert data.values.tolist() == [1000, 1001] and data.intensities is None


def _parse_everything(stream: bytes, chunk: int) -> None:
    framer = ReplyFramer(max_reply_bytes=4096)
    for i in range(0, len(stream), chunk):
        for item in framer.feed(stream[i:i + chunk]):
            if isinstance(item, FramingError):
                continue
            for parse in (lambda r: decode_scan(parse_reply(r)), lambda r: parse_info(parse_reply(r))):
                with contextlib.suppress(ScipError):
                    parse(item)


@settings(max_examples=300)
@given(st.binary(max_size=600), st.integers(1, 64))
def test_parser_fed_arbitrary_bytes_raises_only_scip_errors(stream: bytes, chunk: int) -> None:
    _parse_everything(stream + b"\n\n", chunk)
    with contextlib.suppress(ScipError):
        parse_command(stream)


_VALID_STREAM = PP_REPLY + MD_EXAMPLE_DATA + encode_reply(
    b"MD0000108000000", "99", encode_scan_data(99, encode_values(np.arange(1081) * 37 % 60000, 3)))


@settings(max_examples=300)
@given(st.lists(st.tuples(st.integers(0, len(_VALID_STREAM) - 1), st.integers(0, 255)), max_size=6),
       st.integers(1, 200))
def test_parser_fed_mutated_replies_raises_only_scip_errors(edits: list[tuple[int, int]], chunk: int) -> None:
    raw = bytearray(_VALID_STREAM)
    for pos, byte in edits:
        raw[pos] = byte
    _parse_everything(bytes(raw), chunk)


@given(st.binary(max_size=40))
def test_decoders_on_arbitrary_bytes(data: bytes) -> None:
    for fn in (decode_int, lambda d: decode_values(d, 3), lambda d: decode_multi_echo(d, 3),
               lambda d: join_data_lines(d)):
        with contextlib.suppress(ScipError):
            fn(data)
