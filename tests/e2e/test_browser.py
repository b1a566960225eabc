"""The browser client, the avatar demo and the director console in a real browser.

A real ``lipstream serve`` on a free loopback port; Debian's Chromium driven by Playwright
(``playwright-core`` from npm, ``clients/js/node_modules``; no browser download) with a WAV
file as its fake microphone. The node scripts in ``clients/js/test/e2e/`` drive the pages
and write what they saw; the assertions are here. Screenshots go to ``artifacts/e2e/``
(``demo-*.png``, ``director-*.png``: each page at 1280 and 390 px, the director playing,
after a refusal, stopped, with two sessions and after a microphone take), the downloads to
``artifacts/e2e/exports/``.

Needs: ``apt-get install -y chromium espeak-ng nodejs`` and ``npm ci --prefix clients/js``.
A missing piece fails the test (never skips).

Tolerance of "the page's frames match the server's analysis". The fake microphone goes
through Chromium's audio path (file → 48 kHz capture → our worklet → our resampler to the
session's 16 kHz → s16le), and the page's stream starts at an unknown, not frame-aligned
offset into the file (10 ms here). Three checks, from exact to loose:

1. exact: the frames the page received equal the server's analysis of the PCM the page
   sent (saved by the page with ``?record=1``): the client's framing, clock and decoding;
2. tight: against the same file, resampled to 16 kHz (scipy) and shifted by the capture
   offset (found by cross-correlating the sent audio with it): lip-height correlation
   ≥ 0.999 and key agreement ≥ 0.95 over the speech span (measured: 0.9999998 and 1.0):
   what the browser's audio path and our resampler change;
3. loose: against the file exactly as given (48 kHz, from the same capture offset, so the
   framing is the page's): lip-height correlation ≥ 0.88 and key agreement ≥ 0.65. The
   engine analyses 48 kHz input at its own rate (formants.py, D1), so it differs that much
   from its analysis of the same speech resampled to 16 kHz: measured with
   ``analyze_samples`` on this sentence at 46 capture offsets spread over two frames, over
   the speech span, correlation ≥ 0.922 (median 0.967) and key agreement ≥ 0.747 (median
   0.885). The key images are peaks and holds of the lip height, so a small change of the
   height moves a hold by a frame. This bound is about the engine, not the client; check 2
   is the client's. (Not aligned, the framings differ by up to a frame and the agreement
   fell to 0.62 once.)

and every frame of the leading and trailing silence is closed.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import os
import re
import shutil
import socket
import subprocess
import tempfile
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.io import wavfile
from scipy.signal import resample_poly

import harness

ROOT = Path(__file__).resolve().parents[2]
JS = ROOT / "clients" / "js"
E2E = JS / "test" / "e2e"
ARTIFACTS = ROOT / "artifacts" / "e2e"
CHROMIUM = "/usr/bin/chromium"

# One pytest-xdist worker runs this module: one server fixture, and ARTIFACTS (the server's
# log, the scripts' results) written by one process.
pytestmark = pytest.mark.xdist_group("browser")

SENTENCE = "Bob made a map of the bay. Please, pass me the paper plates."
RATE = 48000  # the fake microphone's file; Chromium captures at 48 kHz
LEAD_S = 1.5  # silence before the speech
TAIL_S = 3.0  # silence after it
#: (min lip-height correlation, min key agreement) vs the 16 kHz and the 48 kHz analysis.
TOL_16K = (0.999, 0.95)
TOL_48K = (0.88, 0.65)
#: Hang guard for one node script (not a timing assertion).
SCRIPT_TIMEOUT_S = 180


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def node() -> str:
    exe = shutil.which("node")
    assert exe, "node is required by the browser tests (apt-get install nodejs)"
    return exe


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    """A real ``lipstream serve`` on a free loopback port; yields its http:// base URL."""
    port = free_port()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    log = (ARTIFACTS / "serve.log").open("wb")
    proc = harness.spawn(
        [*harness.LIPSTREAM, "serve", "--host", "127.0.0.1", "--port", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"

    def healthy() -> bool:
        assert proc.poll() is None, "lipstream serve exited; see artifacts/e2e/serve.log"
        try:
            with urllib.request.urlopen(f"{base}/healthz", timeout=harness.WAIT) as r:
                return bool(r.status == 200)
        except OSError:
            return False

    try:
        harness.wait_until(healthy, "lipstream serve answering /healthz", harness.START)
        yield base
    finally:
        harness.stop(proc)
        log.close()


@pytest.fixture(scope="module")
def mic_wav(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """espeak-ng speech at 48 kHz with silence padding: (path, duration in s)."""
    tmp = tmp_path_factory.mktemp("mic")
    espeak = shutil.which("espeak-ng")
    assert espeak, "espeak-ng is required by the browser tests (apt-get install espeak-ng)"
    subprocess.run(
        [espeak, "-v", "en-us", "-w", str(tmp / "s.wav"), SENTENCE],
        check=True,
        timeout=harness.deadline(60),
    )
    sr, x = wavfile.read(tmp / "s.wav")
    y = resample_poly(x.astype(np.float64), RATE // 150, sr // 150) if sr != RATE else x
    y = np.clip(np.round(y), -32768, 32767).astype(np.int16)
    z = np.concatenate(
        [np.zeros(int(LEAD_S * RATE), np.int16), y, np.zeros(int(TAIL_S * RATE), np.int16)]
    )
    path = tmp / "speech-48k.wav"
    wavfile.write(path, RATE, z)
    return path, z.size / RATE


def analyze(base: str, wav: Path, **query: Any) -> bytes:
    qs = "&".join(f"{k}={v}" for k, v in query.items())
    req = urllib.request.Request(f"{base}/v1/analyze?{qs}", data=wav.read_bytes(), method="POST")
    with urllib.request.urlopen(req, timeout=harness.deadline(60)) as r:
        return bytes(r.read())


def run_script(name: str, **kw: Any) -> dict[str, Any]:
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} missing: apt-get install -y chromium"
    assert (JS / "node_modules" / "playwright-core").is_dir(), "run: npm ci --prefix clients/js"
    out = ARTIFACTS / "results"
    cmd = [node(), str(E2E / name), "--out", str(out), "--artifacts", str(ARTIFACTS)]
    for k, v in kw.items():
        cmd += [f"--{k}", str(v)]
    # Its own process group: a time-out takes Chromium down with node.
    proc = harness.run(
        cmd, cwd=JS, capture_output=True, text=True, timeout=harness.deadline(SCRIPT_TIMEOUT_S)
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout}\n{proc.stderr}"
    result: dict[str, Any] = json.loads((out / name.replace(".mjs", ".json")).read_text())
    return result


def sample_lag(got: np.ndarray, ref: np.ndarray, max_lag: int) -> int:
    """Sample offset d with got[i] ≈ ref[i + d] (|d| ≤ max_lag), by FFT cross-correlation."""
    n = 1 << int(np.ceil(np.log2(got.size + ref.size)))
    c = np.fft.irfft(np.fft.rfft(ref, n) * np.conj(np.fft.rfft(got, n)), n)
    lags = np.r_[np.arange(0, max_lag + 1), np.arange(-max_lag, 0)]
    return int(lags[np.argmax(c[lags])])


def best_lag(page: np.ndarray, ref: np.ndarray, max_lag: int) -> tuple[int, float]:
    """Lag L (page[i] ≈ ref[i - L]) maximising the correlation, and that correlation."""
    best = (0, -2.0)
    for lag in range(-max_lag, max_lag + 1):
        i0 = max(0, lag)
        i1 = min(page.size, ref.size + lag)
        if i1 - i0 < 24:
            continue
        a, b = page[i0:i1], ref[i0 - lag : i1 - lag]
        if a.std() == 0 or b.std() == 0:
            continue
        c = float(np.corrcoef(a, b)[0, 1])
        if c > best[1]:
            best = (lag, c)
    return best


# --- unit tests of the JS client (node's test runner) -------------------------------------


def test_js_unit_tests() -> None:
    files = sorted(str(p) for p in (JS / "test").glob("*.test.mjs"))
    assert files, "no JS unit tests found"
    proc = harness.run(
        [node(), "--test", *files],
        cwd=JS,
        capture_output=True,
        text=True,
        timeout=harness.deadline(120),
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "# fail 0" in proc.stdout


#: Launches Chromium as the e2e scripts do, closes it, and prints where its profile was.
LAUNCH_AND_CLOSE = """
import { existsSync } from "node:fs";
import { launch } from "./test/e2e/browser.mjs";
const [wav, parent] = process.argv.slice(1);
const ctx = await launch(wav, parent ? { profileParent: parent } : undefined);
const page = await ctx.newPage();
await page.goto("about:blank");
const dir = ctx.userDataDir ?? null;
const during = dir !== null && existsSync(dir);
await ctx.close();
console.log(JSON.stringify({ dir, during, after: dir !== null && existsSync(dir) }));
"""


@pytest.mark.parametrize("parent", ["default", "given"])
def test_the_browser_profile_is_removed_when_the_browser_closes(
    tmp_path: Path, parent: str
) -> None:
    """The e2e scripts' Chromium profile (``launch`` in browser.mjs) is a fresh directory
    that ``close()`` removes: nothing is left in the system's temporary directory, where
    the caller put the profile, or in the home directory (Chromium's crash reporter
    writes ~/.config/chromium otherwise). TMPDIR and HOME are directories of this
    test's (so that other runs on the machine do not count); TMPDIR is short: Chromium
    puts a Unix socket in it."""
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} missing: apt-get install -y chromium"
    assert (JS / "node_modules" / "playwright-core").is_dir(), "run: npm ci --prefix clients/js"
    given = tmp_path / "artifacts"
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_")}
    with tempfile.TemporaryDirectory(prefix="lipstream-t-") as tmp_dir:
        tmp = Path(tmp_dir)
        argv = [node(), "--input-type=module", "-e", LAUNCH_AND_CLOSE, str(tmp_path / "x.wav")]
        if parent == "given":
            argv.append(str(given))
        proc = harness.run(
            argv,
            cwd=JS,
            env={**env, "TMPDIR": str(tmp), "HOME": str(home)},
            capture_output=True,
            text=True,
            timeout=harness.deadline(SCRIPT_TIMEOUT_S),
        )
        assert proc.returncode == 0, proc.stdout + proc.stderr
        seen = json.loads(proc.stdout.strip().splitlines()[-1])
        left = sorted(p.name for p in tmp.iterdir())
    assert not left, left  # nothing of the browser's in the temporary directory
    assert not list(home.rglob("*")), list(home.rglob("*"))  # nor in the home directory
    where = tmp if parent == "default" else given
    assert seen["dir"] and Path(seen["dir"]).parent == where and seen["during"], seen
    assert not seen["after"], seen
    if parent == "given":
        assert not list(given.iterdir()), list(given.iterdir())


def test_static_files_served(server: str) -> None:
    for path, ctype in [
        ("/", "text/html"),
        ("/director", "text/html"),
        ("/js/lipstream/lipstream.js", "text/javascript"),
        ("/js/lipstream/capture-worklet.js", "text/javascript"),
        ("/img/mouth/key-2.svg", "image/svg+xml"),
    ]:
        with urllib.request.urlopen(server + path, timeout=harness.WAIT) as r:
            assert r.status == 200
            assert r.headers["Content-Type"].startswith(ctype), (path, r.headers["Content-Type"])


# --- the avatar demo ----------------------------------------------------------------------


def test_demo_follows_the_microphone(server: str, mic_wav: tuple[Path, float]) -> None:
    wav, duration = mic_wav
    res = run_script("demo.mjs", base=server, wav=wav, duration=duration)
    assert not [e for e in res["log"] if "pageerror" in e], res["log"]
    ref = json.loads(analyze(server, wav))
    first = res["before"]
    frames = [f for f in res["frames"] if f["session"] == first]
    assert res["started"]["sample_rate"] == 16000 and res["started"]["format"] == "json"
    assert res["started"]["latency_ms"] == pytest.approx(ref["latency_ms"], abs=0.1)
    assert f"{res['started']['latency_ms']:.1f} ms" in res["latencyText"]
    assert "streaming" in res["settingsText"]

    # Frames arrive in order, each once, with audio times on the session's clock.
    idx = [f["frame"] for f in frames]
    assert idx == list(range(len(idx)))
    assert all(f["sample"] == (f["frame"] * 16000) // 24 for f in frames)
    t = np.array([f["audioTime"] for f in frames])
    samples = np.array([f["sample"] for f in frames])
    assert np.allclose(t - t[0], (samples - samples[0]) / 16000, atol=1e-6)

    # 1. Exact: the frames the page got are the server's analysis of the audio it sent.
    sent_wav = ARTIFACTS / "results" / "demo-sent.wav"
    sent = json.loads(analyze(server, sent_wav))["frames"]
    n = min(len(sent), len(frames)) - 2  # the connection was dropped at the end
    assert n > 24 * (duration + 1)
    assert [(f["key"], f["lip_height"], f["sample"]) for f in frames[:n]] == [
        (f["key"], f["lip_height"], f["sample"]) for f in sent[:n]
    ]

    # 2. Within tolerance: the same file analysed by the server (tolerance: module doc).
    x48 = wavfile.read(wav)[1].astype(np.float64)
    x16 = resample_poly(x48, 1, 3)
    got = wavfile.read(sent_wav)[1].astype(np.float64)
    d = sample_lag(got, x16, max_lag=16000)  # got[i] ≈ x16[i + d]
    shifted = x16[d:] if d >= 0 else np.concatenate([np.zeros(-d), x16])
    wav16 = wav.with_name("speech-16k-aligned.wav")
    wavfile.write(wav16, 16000, np.clip(np.round(shifted), -32768, 32767).astype(np.int16))
    # The file as given, at 48 kHz, from the capture offset on (the page's framing).
    x48_int = wavfile.read(wav)[1]
    shifted48 = (
        x48_int[3 * d :] if d >= 0 else np.concatenate([np.zeros(-3 * d, np.int16), x48_int])
    )
    wav48 = wav.with_name("speech-48k-aligned.wav")
    wavfile.write(wav48, RATE, shifted48)
    page_lip = np.array([f["lip_height"] for f in frames])
    page_key = np.array([f["key"] for f in frames])
    report: dict[str, Any] = {"capture_offset_samples_16k": d}
    for name, ref_json, (min_corr, min_agree) in [
        ("16k", json.loads(analyze(server, wav16)), TOL_16K),
        ("48k", json.loads(analyze(server, wav48)), TOL_48K),
    ]:
        ref_lip = np.array([f["lip_height"] for f in ref_json["frames"]])
        ref_key = np.array([f["key"] for f in ref_json["frames"]])
        lag, _ = best_lag(page_lip, ref_lip, max_lag=48)
        speech = np.flatnonzero(ref_key > 0)
        s0, s1 = int(speech[0]), int(speech[-1]) + 1
        span = np.arange(s0, s1)
        assert span[-1] + lag < page_key.size, "the page did not receive the whole file"
        agree = float(np.mean(page_key[span + lag] == ref_key[span]))
        corr = float(np.corrcoef(page_lip[span + lag], ref_lip[span])[0, 1])
        report[name] = {"lag_frames": lag, "corr": corr, "key_agreement": agree}
        (ARTIFACTS / "results" / "demo-agreement.json").write_text(json.dumps(report))
        assert corr >= min_corr, f"{name}: lip-height correlation {corr:.4f} at lag {lag}"
        assert agree >= min_agree, f"{name}: key agreement {agree:.3f} at lag {lag}"

    # Closed in silence: the page's frames of the leading and trailing padding.
    lead = page_key[max(0, lag) : s0 + lag - 6]
    tail = page_key[s1 + lag + 6 :]
    assert lead.size >= 12 and tail.size >= 48, (lead.size, tail.size)
    assert not lead.any() and not tail.any(), (lead, tail)

    # The DOM mouth moved while speech played and is closed in the silence after it. The
    # states it took while speech played: its changes (recorded by the page as they
    # happen) and the samples (which, on a busy machine, can miss a short closure).
    t_speech = ((s0 + lag) / 24, (s1 + lag) / 24)
    shown = [*res["domChanges"], *res["dom"]]
    in_speech = {d["key"] for d in shown if t_speech[0] <= d["time"] <= t_speech[1]}
    assert {1, 2} & in_speech and 0 in in_speech, in_speech
    after = [d["key"] for d in res["dom"] if d["time"] > t_speech[1] + 0.5]
    assert after and not any(after), after

    # The room view in the second tab saw the same frames.
    watched = {f["frame"]: f for f in res["watchFrames"] if f["session"] == first}
    assert len(watched) >= 0.9 * len(frames)
    for f in frames:
        if f["frame"] in watched:
            w = watched[f["frame"]]
            assert (w["key"], w["lip_height"], w["sample"]) == (
                f["key"],
                f["lip_height"],
                f["sample"],
            )
    assert any(w["key"] > 0 for w in watched.values())

    # A dropped connection: the client reconnected and streamed on in a new session.
    assert res["reconnects"] >= 1
    assert any(f["session"] != first for f in res["frames"])

    # Readable at 1280 and 390 px: no horizontal scrolling, every row of the session and
    # frame tables as text (the session's tuning as names and values, not
    # "[object Object]"), and each of the twelve drawings labelled.
    for name in ("layoutWide", "layoutPhone"):
        lay = res[name]
        assert_readable(lay, name)
        tuning = next(r["text"][1] for r in lay["rows"] if r["text"][0] == "tuning")
        assert "tau1 " in tuning and "smoothing " in tuning, tuning
        chips = lay["chips"]
        assert len(chips) == 12, chips
        assert all(c["caption"].strip() and c["visible"] and not c["clipped"] for c in chips), chips
        captions = [c["caption"] for c in chips]
        assert captions[:3] == ["0 closed", "1 partly open", "2 open"], captions
        assert "strongly rounded" in captions and "silent" in captions, captions


# --- the session tables -------------------------------------------------------------------


def test_session_table_names_fit_on_one_line(server: str, tmp_path: Path) -> None:
    """The session table (``started``'s fields) of the demo and the director at 1280 and
    390 px: every field name on one line (``lookahead_frames`` wrapped at both widths),
    nothing clipped, no horizontal scrolling. A real ``started``, from a real session."""
    import asyncio

    from lipstream import client

    port = int(server.rsplit(":", 1)[1])
    x = np.zeros(1600, np.int16)
    result = asyncio.run(
        asyncio.wait_for(
            client.stream_samples(f"ws://127.0.0.1:{port}", x, 16000, room="tables"),
            harness.WAIT,
        )
    )
    started = result.started.to_dict()
    assert "lookahead_frames" in started and "latency_samples" in started, started
    path = tmp_path / "started.json"
    path.write_text(json.dumps(started))
    res = run_script("tables.mjs", base=server, started=path)
    assert set(res) == {f"{p}-{w}" for p in ("demo", "director") for w in (1280, 390)}
    for name, lay in res.items():
        assert lay["scrollWidth"] <= lay["width"], (name, lay["scrollWidth"], lay["width"])
        keys = {r["key"]: r for r in lay["rows"]}
        assert set(keys) == set(started) - {"type", "v"}, (name, sorted(keys))
        wrapped = {k: r["keyLines"] for k, r in keys.items() if r["keyLines"] != 1}
        assert not wrapped, (name, wrapped)
        assert not [k for k, r in keys.items() if r["clipped"]], (name, lay["rows"])


# --- the director console -----------------------------------------------------------------


def check_export(fmt: str, data: bytes) -> None:
    """Parse one export; raise if it does not parse as its format."""
    text = data.decode("utf-8")
    assert text.strip(), f"{fmt}: empty"
    if fmt == "json":
        d = json.loads(text)
        assert d["frames"] and {"frame", "key", "lip_height"} <= set(d["frames"][0])
    elif fmt == "rhubarb-json":
        d = json.loads(text)
        assert d["mouthCues"], d
    elif fmt == "rhubarb-tsv":
        rows = [line.split("\t") for line in text.splitlines() if line.strip()]
        assert rows and all(len(r) >= 2 for r in rows)
        [float(r[0]) for r in rows]
    elif fmt == "rhubarb-xml":
        assert ET.fromstring(text) is not None
    elif fmt == "csv":
        rows = list(csv.reader(io.StringIO(text)))
        assert len(rows) >= 2 and all(len(r) == len(rows[0]) for r in rows)
    elif fmt == "moho":
        assert text.splitlines()[0].startswith("MohoSwitch")
    elif fmt == "aejsx":
        assert text.count("{") == text.count("}")
    else:
        raise AssertionError(f"unknown format {fmt}")


#: The director test plays the speech this many times over, so that the file is still
#: playing through all of its setting changes however slowly the machine runs.
DIRECTOR_REPEATS = 3


def test_director_console(server: str, mic_wav: tuple[Path, float]) -> None:
    rate, x = wavfile.read(mic_wav[0])
    wav = mic_wav[0].with_name("speech-48k-x3.wav")
    wavfile.write(wav, rate, np.tile(x, DIRECTOR_REPEATS))
    res = run_script("director.mjs", base=server, wav=wav)
    assert not [e for e in res["log"] if "pageerror" in e], res["log"]

    # It plotted: lip-height line, waveform and open-key blocks are on the canvas.
    plot = res["plot"]
    assert plot["lip"] > 200 and plot["wave"] > 200 and plot["keyOpen"] > 20, plot
    assert_no_joined_sessions(plot)

    # Settings were applied to the running stream: each change restarted the session.
    log = res["startedLog"]
    before, tau, smooth, after_refusal = log
    assert after_refusal["gender"] == "female" and after_refusal["fps"] == 30
    assert res["restarts"] >= 5 and res["sessions"] >= 5
    by_session: dict[str, list[dict[str, Any]]] = {}
    for f in res["frames"]:
        by_session.setdefault(f["session"], []).append(f)
    assert any(fs[0]["dur"] == pytest.approx(1 / 30) and len(fs) > 10 for fs in by_session.values())
    # τ1 and smoothing went to the server in start.tuning; each session echoed them.
    assert res["tuningSupported"] is True
    # The first session ran on the engine's defaults (which the controls then showed).
    assert before["tuning"]["tau1"] != 0.03 and before["tuning"]["smoothing"] != 9
    assert tau["tuning"]["tau1"] == 0.03
    assert tau["tuning"]["smoothing"] == before["tuning"]["smoothing"]
    assert smooth["tuning"]["tau1"] == 0.03 and smooth["tuning"]["smoothing"] == 9
    assert len({before["session"], tau["session"], smooth["session"]}) == 3
    # Wider smoothing reaches further ahead: the session's announced latency grew with it.
    assert smooth["latency_samples"] > tau["latency_samples"]
    # smoothing=4 (even) was refused with the value named, and the page went back to 9;
    # the status line says so (not just "streaming").
    assert "smoothing=4" in res["tuningError"] and after_refusal["tuning"]["smoothing"] == 9
    status = res["statusAfterRefusal"]
    assert "streaming" in status and "refused" in status and "smoothing=4" in status, status
    assert "smoothing=9" in status, status

    # The layout: nothing wider than the window at 1280 and 390 px, every row of the
    # session table readable (no "[object Object]", nothing clipped or in the next panel).
    for name in ("layoutPlaying", "layoutWide", "layoutPhone"):
        assert_readable(res[name], name)
    rows = {r["text"][0]: r["text"][1] for r in res["layoutWide"]["rows"]}
    assert "tau1 0.03" in rows["tuning"] and "smoothing 9" in rows["tuning"], rows["tuning"]
    assert "rhubarb" in rows["outputs"], rows
    # On a phone the plot is drawn at its real size (not a 1400 px drawing shrunk to a
    # strip): tall enough to read, one canvas pixel per screen pixel, a shorter window.
    phone = res["plotPhone"]
    assert phone["cssHeight"] >= 240 and phone["cssWidth"] <= 390, phone
    assert phone["width"] == round(phone["cssWidth"] * phone["dpr"]) and phone["dpr"] >= 1
    assert phone["windowS"] == 3 and phone["lip"] > 100, phone
    # The legend names every key image and viseme colour.
    keys = {e["text"]: e["colour"] for e in res["legend"] if e["group"] == "key"}
    visemes = {e["text"]: e["colour"] for e in res["legend"] if e["group"] == "viseme"}
    assert set(keys) == {"0 closed", "1 partly open", "2 open"}, keys
    assert {"closed", "strongly spread", "neutral", "tightly rounded", "silent"} <= set(visemes)
    assert len(visemes) == 9 and len(set(visemes.values())) == 9, visemes
    assert len(set(keys.values())) == 3, keys

    # Typing τ1 and clicking Stop stopped the running session: no new session first.
    b, a = res["beforeStop"], res["afterStop"]
    assert a["sessions"] == b["sessions"] and a["session"] == b["session"], (b, a)
    assert a["ended"]["session"] == b["session"] and a["ended"]["frames"] > 30, a
    assert a["status"] == f"done: {a['ended']['frames']} frames", a
    assert a["tau1"] == "0.04"  # kept for the next stream
    assert res["plotStopped"]["lip"] > 200, "the plot was wiped by Stop"
    # The second stream on the page started with it, and its trace is its own.
    second = res["second"]
    assert second["tuning"]["tau1"] == 0.04 and second["session"] != b["session"]
    two = res["plotTwo"]
    assert_no_joined_sessions(two)
    trace_of = {t["session"]: t for t in two["traces"]}
    assert {b["session"], second["session"]} <= set(trace_of), ("both sessions in view", trace_of)
    first_t, second_t = trace_of[b["session"]], trace_of[second["session"]]
    # Both are on screen, with a gap between them (where a joining line would be drawn).
    assert second_t["x0"] - first_t["x1"] > 8, (first_t, second_t)
    assert res["fileEnded"]["type"] == "ended"

    # Exports: every format answers 200, is named after the file, and is exactly what the
    # server's analysis in that format gives with the settings the controls show.
    hint = res["exportHintPlaying"]
    assert "speech-48k-x3.wav" in hint and "load a WAV" not in hint, hint
    by_fmt = {e["format"]: e for e in res["exports"]}
    names = {
        "json": "lipstream.json",
        "rhubarb-tsv": "rhubarb.tsv",
        "rhubarb-json": "rhubarb.json",
        "rhubarb-xml": "rhubarb.xml",
        "moho": "dat",
        "aejsx": "jsx",
        "csv": "csv",
    }
    assert set(by_fmt) == set(names)
    t = second["tuning"]
    settings = {
        "fps": 30,
        "gender": "female",
        "tau1": 0.04,
        "tau2": t["tau2"],
        "alpha": t["alpha"],
        "smoothing": 9,
    }
    assert res["controls"] == {k: str(settings[k]) for k in ("tau1", "tau2", "alpha", "smoothing")}
    for fmt, e in by_fmt.items():
        assert e["status"] == 200, e
        assert e["downloaded"] == e["filename"] == f"speech-48k-x3.{names[fmt]}", e
        data = Path(e["path"]).read_bytes()
        check_export(fmt, data)
        assert data == analyze(server, wav, format=fmt, **settings), fmt
    # The settings change this file's frames: the export is not the untuned analysis.
    untuned = json.loads(analyze(server, wav, format="json", fps=30, gender="female"))
    exported = json.loads(Path(by_fmt["json"]["path"]).read_bytes())
    assert [f["lip_height"] for f in exported["frames"]] != [
        f["lip_height"] for f in untuned["frames"]
    ]

    # A microphone take is exported as one, under its own name.
    assert "microphone take" in res["micHint"] and "speech-48k" not in res["micHint"]
    m = res["micExport"]
    assert m["status"] == 200 and re.fullmatch(r"mic-take-\d{8}-\d{6}\.csv", m["downloaded"]), m
    check_export("csv", Path(m["path"]).read_bytes())


def assert_readable(lay: dict[str, Any], name: str) -> None:
    """No horizontal scrolling, no element out of its panel, every table row readable."""
    assert lay["scrollWidth"] <= lay["width"], (name, lay["scrollWidth"], lay["width"])
    assert not lay["outside"], (name, lay["outside"])
    assert lay["rows"], name
    for r in lay["rows"]:
        assert not r["clipped"], (name, r)
        assert all(c.strip() for c in r["text"]), (name, r)
        assert not any("[object" in c for c in r["text"]), (name, r)


def assert_no_joined_sessions(plot: dict[str, Any]) -> None:
    """Each session is one trace, drawn left to right, and between two sessions' traces
    the lip lane has no lip-height pixel: no line joins one session to the next."""
    traces = sorted(plot["traces"], key=lambda t: t["x0"])
    assert traces, plot["traces"]
    sessions = [t["session"] for t in traces]
    assert len(set(sessions)) == len(sessions), sessions
    assert all(t["increasing"] for t in traces), traces
    cols = plot["lipCols"]
    for a, b in itertools.pairwise(traces):
        lo, hi = int(a["x1"]) + 3, int(b["x0"]) - 2  # the 2 px line's own width
        assert a["x1"] <= b["x0"] + 1, ("traces overlap", a, b)
        assert sum(cols[lo:hi]) == 0, ("a line joins two sessions", a, b, cols[lo:hi])
