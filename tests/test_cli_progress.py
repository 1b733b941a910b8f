"""The commands' progress on the terminal: a bar per stage on a TTY, a log line
per step with --verbose or when stderr is not a TTY, nothing with -q."""

import fcntl
import io
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
from dataclasses import replace

import numpy as np
import pytest

from conftest import P_SMALL, small_view
from napari_grain3d._terminal import TerminalProgress, progress_reporter
from napari_grain3d.core.fit2d import FitSettings, iter_fit_atoms_2d
from napari_grain3d.core.types import Aberrations, ProbeParams

LOG_LINE = re.compile(r"^  \[ *\d+\.\d s\] \S.* σ = .* atoms = +\d+")


@pytest.fixture(scope="module")
def image48(tmp_path_factory):
    d = tmp_path_factory.mktemp("progress")
    sv = small_view(n_px=48, seed=11)
    np.save(d / "img.npy", sv.view.image)
    return d, sv


@pytest.fixture(scope="module")
def fit_events(image48):
    """Every Progress of one real 2D fit of the 48 px image (one round: the
    command's fit of the same image repeats this round and goes on)."""
    _, sv = image48
    s = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1e4)), fit_aberrations=False,
                    max_rounds=1)
    gen = iter_fit_atoms_2d(sv.view, s)
    return list(gen)


def open_tty(cols=100):
    """A pseudo-terminal: (master fd, slave as a text stream whose isatty() is True)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, cols, 0, 0))
    attrs = termios.tcgetattr(slave)
    attrs[1] &= ~termios.ONLCR                    # keep '\n' as written (no '\r\n')
    termios.tcsetattr(slave, termios.TCSANOW, attrs)
    return master, os.fdopen(slave, "w", encoding="utf-8", buffering=1)


def report_on_tty(events, cols=100, **options):
    """Feed ``events`` to a progress reporter (``options``) writing to a
    pseudo-terminal; return everything the terminal received."""
    master, tty = open_tty(cols)
    try:
        assert tty.isatty()
        rep = progress_reporter(stream=tty, **options)
        for p in events:
            rep(p)
        rep.close()
        tty.flush()
        return drain(master)
    finally:
        tty.close()
        os.close(master)


def drain(master, timeout=0.2):
    out = b""
    while select.select([master], [], [], timeout)[0]:
        try:
            chunk = os.read(master, 65536)
        except OSError:
            break
        if not chunk:
            break
        out += chunk
    return out.decode("utf-8", "replace")


def bare_cr(text):
    """Carriage returns that redraw a line (not part of a line end)."""
    return len(re.findall(r"\r(?!\n)", text))


def test_fit2d_on_a_terminal_draws_one_bar_not_a_line_per_step(image48, fit_events):
    """`grain3d fit2d` with stderr on a pseudo-terminal: the fit is one bar redrawn
    in place (carriage returns), with the phase and σ; a handful of lines in all."""
    d, _ = image48
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))
    p = subprocess.Popen([sys.executable, "-m", "napari_grain3d.cli", "fit2d",
                          str(d / "img.npy"), "--pixel-size", str(P_SMALL), "-o",
                          str(d / "tty"), "--no-fit-aberrations", "--mask", "none"],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    raw = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:                            # EIO: the child closed the terminal
            break
        if not chunk:
            break
        raw += chunk
    p.wait(timeout=300)
    os.close(master)
    stdout = p.stdout.read().decode()
    err = raw.decode("utf-8", "replace")
    assert p.returncode == 0, err
    assert "atoms, residual" in stdout                  # the summary stays on stdout
    assert "noise model poisson" in err                 # the decisions are still printed
    assert not LOG_LINE.search(err.replace("\r", "\n"))  # no per-step log lines
    n_steps = len(fit_events)                          # fewer than the command's
    assert n_steps > 12
    lines = err.replace("\r\n", "\n").count("\n")
    assert lines <= 6 < n_steps                        # 4 decisions, one bar
    assert bare_cr(err) >= 3                           # the bar redrawn in place
    bar = err.replace("\r\n", "\n").split("\n")[-2].rsplit("\r", 1)[-1]  # its last state
    assert bar.startswith("fit: 100%|") and "done, σ" in bar and "atoms" in bar
    assert re.search(r"fit: +\d+%\|.*(structure|refine), σ \d", err)


def test_not_a_terminal_gives_the_log_lines(fit_events):
    """stderr redirected (a file, a pipe): one log line per step, as before."""
    buf = io.StringIO()
    rep = progress_reporter(stream=buf)
    for p in fit_events:
        rep(p)
    rep.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == len(fit_events)
    assert all(LOG_LINE.match(ln) for ln in lines)
    assert "\r" not in buf.getvalue()
    assert lines[0].split()[3] == "init" and lines[-1].split()[3] == "done"


def test_verbose_on_a_terminal_gives_the_log_lines(fit_events):
    out = report_on_tty(fit_events[:40], verbose=True)
    lines = out.splitlines()
    assert len(lines) == min(40, len(fit_events))
    assert all(LOG_LINE.match(ln) for ln in lines) and bare_cr(out) == 0


def test_quiet_shows_no_progress_but_the_decisions(fit_events):
    from napari_grain3d.core.progress import Progress

    out = report_on_tty([Progress("prepare", 0, float("nan"), 0, 0.0, "img: mask none")]
                        + list(fit_events), quiet=True)
    assert out == "img: mask none\n"


def test_a_terminal_gets_one_bar_per_pipeline_stage(fit_events):
    """The events of ``reconstruct_pair`` (both fits relayed under the pipeline's
    names, then identification, phase 1 and phase 2) draw five bars, each ending
    as one line with its phase, σ and atoms."""
    from napari_grain3d.core.progress import Progress

    events = [Progress("prepare", 0, float("nan"), 0, 0.0, "view 1: noise model poisson")]
    for k in (1, 2):
        events += [replace(p, phase=f"fit2d view {k}", inner_phase=p.phase,
                           inner_fraction=p.fraction, fraction=(k - 1 + p.fraction) * 0.4)
                   for p in fit_events]
    three_d = ([Progress("identify", 0, float("nan"), 120, 0.05,
                         "120 atoms identified (97.0% of the overlap)")]
               + [Progress("positions", i, 500.0 / (i + 1), 120, 0.1, "phase 1")
                  for i in range(6)]
               + [Progress("images", i, 9000.0 - i, 120, 0.5, "phase 2") for i in range(4)]
               + [Progress("done", 0, 8996.0, 120, 1.0, "3D model of 120 atoms")])
    events += [replace(p, inner_phase=p.phase, inner_fraction=p.fraction,
                       fraction=0.8 + 0.15 * p.fraction) for p in three_d]
    events.append(Progress("analyze", 0, float("nan"), 120, 1.0, "θ = 21.80°"))
    master, tty = open_tty(cols=120)
    rep = progress_reporter(stream=tty)
    assert isinstance(rep, TerminalProgress)
    final, _ = final_lines(master, tty, rep, iter(events))
    assert final[0] == "view 1: noise model poisson"
    labels = [ln.split(":")[0] for ln in final[1:]]
    assert labels == ["fit view 1", "fit view 2", "network, identify",
                      "3D phase 1 (positions)", "3D phase 2 (images)"]
    assert "100%" in final[1] and "done, σ" in final[1] and "100%" in final[2]
    assert "120 atoms identified" in final[3]
    assert "6 steps" in final[4] and "positions, χ² 83.3333" in final[4]
    assert "4 steps" in final[5] and "images, σ 8997" in final[5] and "120 atoms" in final[5]
    assert len(final) == 6


def test_a_stage_that_stops_keeps_its_bar_where_it_stopped(fit_events):
    """An error or Ctrl-C mid-fit: the command closes the bar, which must not claim
    100 %."""
    half = [p for p in fit_events if p.fraction < 0.5]
    out = report_on_tty(half)
    last = out.rstrip("\n").rsplit("\r", 1)[-1]
    assert last.startswith("fit:") and "100%" not in last
    assert f"{half[-1].n_atoms} atoms" in last


@pytest.fixture(scope="module")
def pair96_models():
    """The 96 px sample pair and 2D models at its true atoms (no fitting)."""
    from napari_grain3d.core.samples import sample_pair
    from napari_grain3d.core.types import Model2D

    pair = sample_pair(size_px=96, fov_A=15.0)

    def model(sv):
        n = len(sv.truth_A)
        return Model2D(positions=sv.truth_A, intensities=np.ones(n),
                       uncertainties=np.full((n, 2), 0.02), Z=np.full(n, 6), probe=sv.probe,
                       background=3.0, scale=1.0, pixel_size=sv.view.pixel_size,
                       image_shape=sv.view.shape)
    return pair, model(pair.view1), model(pair.view2)


def final_lines(master, tty, rep, gen):
    """Run the pipeline generator ``gen`` into ``rep`` on the terminal; the
    lines as they stand at the end, and the error if one stopped it."""
    chunks, error = [], None
    try:
        while True:
            try:
                p = next(gen)
            except StopIteration:
                break
            except ValueError as exc:
                error = exc
                break
            rep(p)
            chunks.append(drain(master, 0.0))
        rep.close()
        chunks.append(drain(master))
    finally:
        tty.close()
        os.close(master)
    return [ln.rsplit("\r", 1)[-1] for ln in "".join(chunks).split("\n") if ln.strip()], error


def test_the_real_pipeline_draws_identify_and_phase_1_bars(pair96_models):
    from napari_grain3d.core.pipeline import iter_reconstruct_pair
    from napari_grain3d.core.reconstruct import ReconstructSettings

    pair, m1, m2 = pair96_models
    gen = iter_reconstruct_pair(pair.view1.view, pair.view2.view, model1=m1, model2=m2,
                                prepare=False, settings=ReconstructSettings(
                                    tilt1_deg=0, tilt2_deg=20, axis_deg=pair.axis_deg,
                                    image_phase=False))
    master, tty = open_tty(cols=120)
    lines, error = final_lines(master, tty, progress_reporter(stream=tty), gen)
    assert error is None
    assert [ln.split(":")[0] for ln in lines] == ["network, identify",
                                                 "3D phase 1 (positions)"]
    assert "100%" in lines[0] and "atoms identified" in lines[0]
    assert re.search(r"\d+ steps \[.*positions, χ² [-+\d.e]+, \d+ atoms\]", lines[1])


def test_a_pipeline_that_fails_leaves_its_bars_where_they_stopped(pair96_models):
    """The pipeline's own relay of a fit (view 2 fitted, from no atoms, no rounds:
    it finds none), then identification refuses: the fit's bar is full, the
    identification's is not, and the error is the caller's to print."""
    from napari_grain3d.core.pipeline import iter_reconstruct_pair
    from napari_grain3d.core.reconstruct import ReconstructSettings

    pair, m1, _ = pair96_models
    gen = iter_reconstruct_pair(pair.view1.view, pair.view2.view, model1=m1, prepare=False,
                                fit_settings=FitSettings(init="empty", max_rounds=0),
                                settings=ReconstructSettings(tilt1_deg=0, tilt2_deg=20,
                                                             axis_deg=pair.axis_deg))
    master, tty = open_tty(cols=120)
    lines, error = final_lines(master, tty, progress_reporter(stream=tty), gen)
    assert "view 2 has 0 atoms" in str(error)
    assert [ln.split(":")[0] for ln in lines] == ["fit view 2", "network, identify"]
    assert "100%" in lines[0] and "done" in lines[0] and "0 atoms" in lines[0]
    assert "100%" not in lines[1]
