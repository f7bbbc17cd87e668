"""PNGs of an analysis (matplotlib Agg, no display): step response with its spread band,
spectra at rest / moving, and the frequency-over-time map (spectrogram)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.core.analysis.report import Analysis
from app.core.analysis.spectra import SPECTRA, spectrogram

_LABELS = {"gyro": "gyro rate", "encoder_rate": "encoder rate", "duty": "motor duty"}


def _figure(w: float, h: float):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=80)


def plot_paths(path: str | Path) -> list[Path]:
    """``[step, spectra, spectrogram]`` PNG paths for ``--plot PATH`` (PATH itself is the step plot)."""
    path = Path(path)
    stem = path.with_suffix("")
    return [path, Path(f"{stem}-spectra.png"), Path(f"{stem}-spectrogram.png")]


def draw_step(fig, result: Analysis) -> None:
    """Mean step response +/- one standard deviation per axis, on ``fig``."""
    ax = fig.subplots()
    unit = "rate" if result.loop == "vel" else "position"
    for name, a in result.axes.items():
        e = a.step
        if not e.usable:
            ax.plot([], [], label=f"{name}: no usable window")
            continue
        m = e.metrics
        line, = ax.plot(e.t_s, e.mean, lw=1.5,
                        label=f"{name}: rise {m['rise_time_s']:.3f} s, overshoot {m['overshoot_pct']:.1f} %, "
                              f"{len(e.windows)}/{e.windows_total} windows")
        ax.fill_between(e.t_s, e.mean - e.std, e.mean + e.std, color=line.get_color(), alpha=0.2, lw=0)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("time since the reference change [s]")
    ax.set_ylabel(f"{unit} step response [1]")
    ax.set_title(f"{result.loop} loop step response (mean +/- 1 sd over windows)")
    ax.grid(True)
    ax.legend(loc="lower right", fontsize=8)


def draw_spectra(fig, result: Analysis) -> None:
    """PSD at rest and moving: a row per axis, a column per quantity, on ``fig``."""
    names = list(result.axes)
    grid = fig.subplots(len(names), len(SPECTRA), squeeze=False, sharex=True)
    for r, name in enumerate(names):
        for c, q in enumerate(SPECTRA):
            ax = grid[r][c]
            for reg, style in (("rest", "b-"), ("moving", "r-")):
                s = result.axes[name].spectra[q][reg]
                if s.segments:
                    ax.semilogy(s.freq_hz, np.maximum(s.psd, 1e-12), style, lw=1, label=f"{reg} {s.seconds:.0f} s")
            peaks = result.axes[name].spectra[q]["rest"].peaks(1)
            title = f"{name} {_LABELS[q]}"
            if peaks:
                title += f" (rest peak {peaks[0]['freq_hz']:.1f} Hz)"
            ax.set_title(title, fontsize=9)
            ax.grid(True, which="both", alpha=0.4)
            if r == len(names) - 1:
                ax.set_xlabel("frequency [Hz]")
            if c == 0:
                ax.set_ylabel("PSD")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    fig.tight_layout()


def draw_spectrogram(fig, result: Analysis, quantity: str = "gyro") -> None:
    """Frequency over time of ``quantity`` (dB), one panel per axis, on ``fig``."""
    names = list(result.axes)
    axs = fig.subplots(len(names), 1, squeeze=False, sharex=True)
    for r, name in enumerate(names):
        ax = axs[r][0]
        t, f, s = spectrogram(result.signals, quantity, name, result.spectrum_options)
        db = 10.0 * np.log10(np.maximum(s, 1e-12))
        if t.size > 1:
            mesh = ax.pcolormesh(t, f, db, shading="nearest", cmap="viridis",
                                 vmin=float(np.percentile(db, 5)), vmax=float(db.max()))
            fig.colorbar(mesh, ax=ax, label="dB")
        ax.set_ylabel(f"{name} [Hz]")
        ax.set_title(f"{name} {_LABELS[quantity]} PSD over time", fontsize=9)
    axs[-1][0].set_xlabel("session time [s]")
    fig.tight_layout()


def write_plots(result: Analysis, path: str | Path) -> list[Path]:
    """Write the three PNGs (see :func:`plot_paths`); returns their paths."""
    paths = plot_paths(path)
    n = len(result.axes)
    fig = _figure(9, 5)
    draw_step(fig, result)
    fig.savefig(paths[0])
    fig = _figure(12, 2.6 * n + 0.6)
    draw_spectra(fig, result)
    fig.savefig(paths[1])
    fig = _figure(10, 2.4 * n + 0.6)
    draw_spectrogram(fig, result)
    fig.savefig(paths[2])
    result.plots = [str(p) for p in paths]
    return paths
