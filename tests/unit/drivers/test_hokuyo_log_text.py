"""Garbage from the LIDAR reaches the log as a short excerpt with its length, not kilobytes of bytes."""

from __future__ import annotations

from marted.drivers.hokuyo.link import LOG_TEXT_CHARS, clip_for_log


def test_long_error_text_is_cut_with_its_length() -> None:
    text = "more than one command in b'" + "\\x00\\xff#GARBAGE" * 120 + "'"
    clipped = clip_for_log(text)
    assert clipped == f"{text[:LOG_TEXT_CHARS]}... ({len(text)} chars)"
    assert len(clipped) < 110


def test_short_error_text_is_kept() -> None:
    assert clip_for_log("bad sum char 'x'") == "bad sum char 'x'"
