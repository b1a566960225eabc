"""What a new user trips over at the command line: where the output goes (a bad
``-o``, a closed pipe), WAVs written to a pipe, and ``--set`` names that are not tuning."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from harness import LIPSTREAM, deadline, run, spawn
from lipstream.core.protocol import TUNING_FIELDS
from lipstream.wavfile import WavReader, read_wav

#: Bound of one ``lipstream analyze`` of a few seconds of speech (imports, cached kernels).
ANALYZE = deadline(120)


def lipstream(*args: str, **kw: object) -> subprocess.CompletedProcess[str]:
    return run([*LIPSTREAM, *args], capture_output=True, text=True, timeout=ANALYZE, **kw)


def one_line_error(r: subprocess.CompletedProcess[str], *names: str) -> str:
    """rc 2, nothing on stdout, one line on stderr naming each of ``names``."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


# --- where the output goes ----------------------------------------------------------------


def test_an_output_path_that_cannot_be_written_is_one_line_and_rc_2(
    speech_path: Path, tmp_path: Path
) -> None:
    bad = tmp_path / "no" / "such" / "dir" / "x.json"
    line = one_line_error(lipstream("analyze", str(speech_path), "-o", str(bad)), str(bad))
    assert "No such file or directory" in line, line
    assert not bad.parent.exists()
    # A directory is not a file to write either.
    one_line_error(lipstream("analyze", str(speech_path), "-o", str(tmp_path)), str(tmp_path))


def test_stream_output_path_that_cannot_be_written_is_checked_the_same_way(
    speech_path: Path, tmp_path: Path
) -> None:
    """``stream -o`` writes through the same function; with no server it fails (rc 1) at
    the connection, so the file path is checked by a unit call of that function."""
    from lipstream.output import write_output

    bad = tmp_path / "missing" / "x.json"
    assert write_output(str(bad), [b"{}\n"], "stream") == 2
    good = tmp_path / "x.json"
    assert write_output(str(good), [b"{", b"}\n"], "stream") == 0
    assert good.read_bytes() == b"{}\n"


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_a_closed_output_pipe_ends_quietly(speech_path: Path, fmt: str) -> None:
    """``lipstream analyze a.wav --format csv | head -1``: the reader goes away; the command
    ends with no traceback and nothing on stderr. Deterministic: the pipe's read end is
    closed before the command writes anything, so its first write fails (EPIPE)."""
    proc = spawn(
        [*LIPSTREAM, "analyze", str(speech_path), "--format", fmt],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        proc.stdout.close()
        err = proc.stderr.read().decode()
        code = proc.wait(timeout=ANALYZE)
    finally:
        proc.kill()
        proc.wait(timeout=ANALYZE)
    assert err == "", err
    assert code == 1


# --- WAVs written to a pipe ---------------------------------------------------------------


def _wav(pcm: bytes, rate: int, riff_size: int, data_size: int) -> bytes:
    fmt = struct.pack("<HHIIHH", 1, 1, rate, 2 * rate, 2, 16)
    return (
        b"RIFF"
        + struct.pack("<I", riff_size)
        + b"WAVEfmt "
        + struct.pack("<I", 16)
        + fmt
        + b"data"
        + struct.pack("<I", data_size)
        + pcm
    )


@pytest.mark.parametrize("placeholder", [0xFFFFFFFF, 0x7FFFF000])
def test_streaming_wav_sizes_mean_until_the_end(placeholder: int) -> None:
    x = (np.sin(np.arange(8000) / 7.0) * 12000).astype("<i2")
    pcm = x.tobytes()
    exact, rate = read_wav(_wav(pcm, 16000, 36 + len(pcm), len(pcm)))
    piped, rate2 = read_wav(_wav(pcm, 16000, (placeholder + 36) & 0xFFFFFFFF, placeholder))
    assert rate == rate2 == 16000
    np.testing.assert_array_equal(piped, exact)
    r = WavReader("piped")
    r.push(_wav(pcm, 16000, placeholder, placeholder))
    r.finish()
    assert r.until_end and r.samples_out == x.size


def test_a_real_size_that_the_file_does_not_hold_is_still_refused() -> None:
    pcm = np.zeros(100, "<i2").tobytes()
    from lipstream.wavfile import BadAudio

    with pytest.raises(BadAudio, match="declares 1000 bytes"):
        read_wav(_wav(pcm, 16000, 1036, 1000))


def test_espeak_ng_written_to_a_pipe_is_analysed(tmp_path: Path) -> None:
    """``espeak-ng --stdout "..." > piped.wav`` (data size 0x7FFFF000): analysed to the end,
    the same frames as the same speech written to a file."""
    exe = shutil.which("espeak-ng")
    assert exe, "espeak-ng is required by the tests (apt-get install espeak-ng)"
    piped, written = tmp_path / "piped.wav", tmp_path / "written.wav"
    with piped.open("wb") as fh:
        subprocess.run([exe, "--stdout", "Bob made a map"], stdout=fh, check=True, timeout=60)
    subprocess.run([exe, "-w", str(written), "Bob made a map"], check=True, timeout=60)
    assert struct.unpack_from("<I", piped.read_bytes(), 40)[0] == 0x7FFFF000
    got = lipstream("analyze", str(piped))
    assert got.returncode == 0, got.stderr
    ref = lipstream("analyze", str(written))
    assert ref.returncode == 0, ref.stderr
    assert json.loads(got.stdout) == json.loads(ref.stdout)
    assert json.loads(got.stdout)["duration_s"] > 0.5


# --- --set names that are not tuning ------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "flag"),
    [
        ("fps", "--fps"),
        ("gender", "--gender"),
        ("filter", "--filter"),
        ("lookahead_ms", "--lookahead-ms"),
    ],
)
def test_set_of_a_setting_with_its_own_option_names_that_option(
    speech_path: Path, name: str, flag: str
) -> None:
    one_line_error(lipstream("analyze", str(speech_path), "--set", f"{name}=30"), name, flag)


def test_set_of_an_unknown_name_lists_only_tuning_names(speech_path: Path) -> None:
    line = one_line_error(lipstream("analyze", str(speech_path), "--set", "foo=1"), "'foo'")
    known = line[line.index("known:") :]
    for top in ("'fps'", "'gender'", "'filter'", "'lookahead_ms'", "'sample_rate'"):
        assert top not in known, (top, line)
    for name in TUNING_FIELDS:
        assert f"'{name}'" in known, (name, line)
