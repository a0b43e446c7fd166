"""Deviation card documents: JSON, self-contained HTML, printable PDF (one A4 page per card).

The figures and the PDF use matplotlib (the ``plots`` extra) without pyplot state; the HTML
embeds its one figure as a base64 PNG (``<img class='figure' id='fig-deviation'>``) and has no
scripts, style sheets or links outside the file.  Every document states
:data:`~magheading.analysis.card.SIGN_CONVENTION`.
"""

from __future__ import annotations

import base64
import enum
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .card import SIGN_CONVENTION, CardError, DeviationCard, SiteSource

__all__ = ["OutputFormat", "output_format", "deviation_figure", "render_html", "write_pdf",
           "write_card"]


class OutputFormat(str, enum.Enum):
    """Document kinds, chosen by the output file's extension."""

    HTML = ".html"
    PDF = ".pdf"
    JSON = ".json"


def output_format(path: str | Path, allowed: Sequence[OutputFormat] = tuple(OutputFormat)
                  ) -> OutputFormat:
    """Format from the extension (case-insensitive); the error names the allowed ones."""
    suffix = Path(path).suffix.lower()
    for f in allowed:
        if f.value == suffix:
            return f
    names = ", ".join(f.value for f in allowed)
    raise CardError(f"{path}: unknown output extension {suffix or '(none)'!r}; use one of {names}")


def _figure_module() -> Any:
    try:
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - matplotlib is in the plots extra
        raise CardError("the HTML/PDF card needs matplotlib (install magheading[plots])") from None
    return Figure


def _plot_curves(ax: Any, card: DeviationCard, small: bool = False) -> None:
    k = card.options.band_sigmas
    h = np.r_[card.heading_mag_deg, 360.0]

    def closed(v: np.ndarray) -> np.ndarray:
        return np.r_[v, v[0]]

    dev = closed(card.deviation_deg)
    sig = closed(card.deviation_sigma_deg)
    ax.fill_between(h, dev - k * sig, dev + k * sig, color="#9ecae1", alpha=0.8, lw=0,
                    label=f"±{k:g}σ")
    ax.plot(h, dev, color="#08519c", lw=1.4, label="uncompensated fluxgate (exact)")
    G = np.stack([np.ones_like(h), np.sin(np.radians(h)), np.cos(np.radians(h)),
                  np.sin(np.radians(2 * h)), np.cos(np.radians(2 * h))], axis=-1)
    ax.plot(h, G @ card.terms.value_deg, color="#6baed6", lw=0.9, ls="--",
            label="A–E five-term fit")
    comp = closed(card.compensator_residual_deg)
    ax.plot(h, comp, color="#31a354", lw=1.0, label="after A/B/C compensator")
    res = closed(card.residual_sigma_deg)
    ax.fill_between(h, -k * res, k * res, color="#fdae6b", alpha=0.9, lw=0,
                    label=f"after in-flight compensation (±{k:g}σ)")
    if card.swing is not None:
        s = card.swing
        ax.errorbar(s.heading_mag_deg % 360.0, s.swing_deviation_deg,
                    yerr=k * s.point_sigma_deg, fmt="o", ms=3.5, color="#a50f15", capsize=2,
                    lw=0.8, label="ground swing")
    if card.drift is not None and card.drift.previous is not None:
        d = card.drift
        ax.plot(h, closed(card.deviation_deg - d.curve_change_deg), color="#756bb1", lw=0.9,
                ls=":", label=f"earlier card ({d.previous.source})")
    lim = card.options.deviation_limit_deg
    top = max(float(np.max(np.abs(card.deviation_deg) + k * card.deviation_sigma_deg)), 1.0)
    if top > 0.6 * lim:
        for s_ in (-1, 1):
            ax.axhline(s_ * lim, color="#cb181d", lw=0.8, ls="-.")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlim(0, 360)
    ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlabel("magnetic heading, deg")
    ax.set_ylabel("deviation ψm − ψc, deg (east +)")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=6 if small else 7, loc="best", ncol=2, framealpha=0.85)


def deviation_figure(card: DeviationCard, width_in: float = 8.0, height_in: float = 3.6) -> Any:
    """The curve figure (:class:`matplotlib.figure.Figure`): exact deviation with its band,
    the five-term fit, the residual after a compensator and after in-flight compensation,
    swing points and the earlier card when present."""
    Figure = _figure_module()
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    _plot_curves(fig.add_subplot(1, 1, 1), card)
    return fig


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


# ------------------------------------------------------------------ shared text


def _site_rows(card: DeviationCard) -> list[tuple[str, str]]:
    s = card.site
    d = card.to_dict()["site"]
    pos = ("—" if s.lat_deg is None else
           f"{s.lat_deg:.4f}°, {s.lon_deg:.4f}°" + ("" if s.alt_m is None else f", {s.alt_m:.0f} m"))
    rows = [("aircraft", card.aircraft or "—"),
            ("conditions", card.conditions or "not stated"),
            ("date", "—" if s.date is None else s.date.isoformat()),
            ("position (lat, lon, height above ellipsoid)", pos),
            ("inclination / field",
             f"{d['inclination_deg']:.3f}° / {s.total_nT:.0f} nT" + (
                 f" (σ {d['inclination_sigma_deg']:.3f}° / {d['field_sigma_nT']:.0f} nT)"
                 if s.source is SiteSource.ESTIMATE else " (σ not propagated)")),
            ("horizontal / vertical field", f"{s.horizontal_nT:.0f} nT / {s.vertical_nT:.0f} nT"),
            ("field source", f"{s.source.value}: {s.model}"),
            ("coefficients", card.carrier.source),
            ("covariance", card.carrier.covariance_kind.value)]
    return rows


def _limit_value(c: Any) -> tuple[str, str]:
    if c.unit == "deg":
        return f"{c.limit_deg:.4g}°", f"{c.value_deg:.3g}°"
    return f"{c.limit_deg:.0f} {c.unit}", f"{c.value_deg:.0f} {c.unit}"


# ------------------------------------------------------------------ HTML

_CSS = """
body{font-family:sans-serif;margin:1.5em auto;max-width:62em;color:#222}
h1{font-size:1.45em;margin-bottom:.2em}h2{font-size:1.15em;border-bottom:1px solid #ccc;
margin-top:1.4em}.sign{background:#fff7d6;border:1px solid #e0c060;padding:.4em .6em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
td,th{border:1px solid #bbb;padding:.2em .5em;text-align:right}th{background:#f0f0f0}
td.l,th.l{text-align:left}.fail{color:#b00000;font-weight:bold}.pass{color:#006000}
table.card td,table.card th{min-width:2.6em;text-align:center}
img.figure{max-width:100%;display:block;margin:.6em 0}
@media print{body{margin:0;max-width:none}h2{page-break-after:avoid}}
"""


def _e(v: Any) -> str:
    return html.escape(str(v))


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1,
           cls: str = "", last_left: bool = False) -> str:
    n = len(header)

    def align(i: int) -> str:
        return "l" if i < left or (last_left and i == n - 1) else ""

    th = "".join(f"<th class='{align(i)}'>{_e(h)}</th>" for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(f"<td class='{align(i)}'>{c}</td>"
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    c = f" class='{cls}'" if cls else ""
    return f"<table{c}><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _verdict(flag: bool, yes: str = "pass", no: str = "FAIL") -> str:
    return f"<span class='pass'>{yes}</span>" if flag else f"<span class='fail'>{no}</span>"


def _card_table_html(card: DeviationCard, step: float) -> str:
    c = card.card(step)
    head = "<tr><th class='l'>FOR (magnetic)</th>" + "".join(
        f"<th>{r.for_deg:03.0f}</th>" for r in c.rows) + "</tr>"
    steer = "<tr><th class='l'>STEER (compass)</th>" + "".join(
        f"<td>{r.steer_deg:05.1f}</td>" for r in c.rows) + "</tr>"
    dev = "<tr><td class='l'>deviation ± σ</td>" + "".join(
        f"<td>{r.deviation_deg:+.1f}<br><small>±{r.deviation_sigma_deg:.2f}</small></td>"
        for r in c.rows) + "</tr>"
    return (f"<table class='card' id='card-{c.step_deg:.0f}'><caption>correction card, "
            f"{c.step_deg:g}° steps</caption>{head}{steer}{dev}</table>")


def render_html(card: DeviationCard) -> str:
    """Self-contained HTML text of one card (record and placard)."""
    d = card.to_dict()
    k = card.options.band_sigmas
    title = "Compass deviation card" + (f" — {card.aircraft}" if card.aircraft else "")
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{_e(title)}"
             f"</title><style>{_CSS}</style></head><body>",
             f"<h1>{_e(title)}</h1>",
             f"<p class='sign' id='sign-convention'><b>Sign convention:</b> {_e(SIGN_CONVENTION)}"
             "</p>",
             f"<p>Overall: {_verdict(card.passed, 'all limits pass', 'a limit FAILS')}"
             f" &nbsp; largest deviation {d['max_abs_deviation_deg']:.2f}°; after in-flight "
             f"compensation within ±{card.residual_max_deg:.2f}° ({k:g}σ).</p>",
             "<h2 id='site'>Aircraft, conditions, site</h2>",
             _table(["item", "value"], [[_e(a), _e(b)] for a, b in _site_rows(card)], left=2)]
    png = base64.b64encode(_png(deviation_figure(card))).decode("ascii")
    parts.append("<h2 id='curve'>Deviation of the uncompensated fluxgate channel, level flight"
                 "</h2>")
    parts.append(f"<img class='figure' id='fig-deviation' alt='deviation curve' "
                 f"src='data:image/png;base64,{png}'>")
    parts.append("<h2 id='cards'>Correction cards (FOR / STEER)</h2>")
    parts.append("<p>To fly the magnetic heading FOR, steer the compass reading STEER "
                 "(STEER = FOR − deviation(FOR)).</p>")
    for cc in sorted(card.cards, key=lambda c: c.step_deg):
        parts.append(_card_table_html(card, cc.step_deg))
    if not card.invertible:
        parts.append("<p class='fail'>The compass reading is not monotonic in heading: the card "
                     "is ambiguous.</p>")
    t = card.terms
    rows = [[_e(n), f"{t.value_deg[i]:+.3f}", f"{t.sigma_deg[i]:.3f}",
             f"{t.closed_form_deg[i]:+.3f}"] for i, n in enumerate("ABCDE")]
    parts.append("<h2 id='coefficients'>Coefficients A–E</h2>")
    parts.append(_table(["term", "exact curve, least squares (deg)", "σ (deg)",
                         "closed form SPEC §3 (deg)"], rows))
    parts.append(f"<p>Exact curve minus its five-term fit: up to {t.higher_harmonics_max_deg:.3f}°"
                 " (higher harmonics). The closed forms are first order in the coefficients.</p>")
    parts.append("<h2 id='limits'>Limits</h2>")
    lrows = []
    for lc in card.limits:
        lim, val = _limit_value(lc)
        lrows.append([_e(lc.name), _e(lc.reference), lim, val, _verdict(lc.passed),
                      _e(lc.basis)])
    parts.append(_table(["check", "reference", "limit", "value", "verdict", "basis"], lrows,
                        left=2, last_left=True))
    if card.swing is not None:
        s = card.swing
        f = s.fit
        parts.append("<h2 id='swing'>Ground swing against the in-flight curve</h2>")
        parts.append(f"<p>{_e(f.swing.source)}: {f.swing.heading_mag_deg.size} headings; "
                     f"residual σ {f.residual_sigma_deg:.3f}° ({f.dof} dof). Agreement: χ² = "
                     f"{s.chi2:.2f} on {s.z.size} points, p = {s.p_value:.3g} "
                     f"{_verdict(s.agree, 'agree', 'DISAGREE')} (reading σ: "
                     f"{_e(s.reading_sigma_basis)}).</p>")
        rows = [[_e(n), f"{f.value_deg[i]:+.3f}", f"{f.standard_error_deg[i]:.3f}",
                 f"{t.value_deg[i]:+.3f}", f"{s.term_difference_deg[i]:+.3f}",
                 f"{s.term_difference_sigma_deg[i]:.3f}"] for i, n in enumerate("ABCDE")]
        parts.append(_table(["term", "swing (deg)", "standard error", "in flight",
                             "difference", "σ of difference"], rows))
        prow = [[f"{h % 360:.0f}", f"{sw:+.2f}", f"{c:+.2f}", f"{df:+.2f}", f"{cs:.2f}",
                 f"{z:+.2f}"] for h, sw, c, df, cs, z in zip(
                     s.heading_mag_deg, s.swing_deviation_deg, s.card_deviation_deg,
                     s.difference_deg, s.combined_sigma_deg, s.z, strict=True)]
        parts.append(_table(["heading", "swing", "in flight", "difference", "combined σ", "z"],
                            prow))
    if card.interference is not None:
        it = card.interference
        parts.append("<h2 id='interference'>Switched electrical loads</h2>")
        parts.append(f"<p>Limits: horizontal {it.horizontal_limit_nT:g} nT, vertical "
                     f"{it.vertical_limit_nT:g} nT; loads above {it.load_placard_deg:g}° of heading "
                     f"effect go on the placard. {_e(it.basis)}.</p>")
        rows = [[f"{c.step.time_s:.1f}", _e(c.step.label),
                 f"{c.horizontal_nT:.0f} ± {c.horizontal_sigma_nT:.0f}",
                 f"{c.vertical_nT:.0f} ± {c.vertical_sigma_nT:.0f}",
                 f"{c.heading_effect_deg:+.2f} ± {c.heading_effect_sigma_deg:.2f} at "
                 f"{c.heading_effect_at_deg:.0f}°", _verdict(c.passed),
                 "yes" if c.placard else "no"] for c in it.checks]
        parts.append(_table(["time s", "load", "horizontal step nT", "vertical step nT",
                             "largest heading effect", "verdict", "placard"], rows, left=2))
    if card.drift is not None:
        dr = card.drift
        parts.append("<h2 id='drift'>Drift against an earlier card</h2>")
        parts.append(f"<p>{_e(dr.previous.source)} ({_e(dr.basis)}). Largest change "
                     f"{dr.max_change_deg:+.2f} ± {dr.max_change_sigma_deg:.2f}° at "
                     f"{dr.max_change_at_deg:.0f}°; A–E change χ² = {dr.chi2:.2f} (5 dof), "
                     f"p = {dr.p_value:.3g}. Verdict: <b>{_e(dr.verdict.value)}</b>; new swing "
                     f"warranted: {_verdict(not dr.swing_warranted, 'no', 'YES')}.</p>")
        rows = [[_e(n), f"{dr.term_change_deg[i]:+.3f}", f"{dr.term_change_sigma_deg[i]:.3f}"]
                for i, n in enumerate("ABCDE")]
        parts.append(_table(["term", "change (deg)", "σ"], rows))
        if dr.reasons:
            parts.append("<ul>" + "".join(f"<li>{_e(r)}</li>" for r in dr.reasons) + "</ul>")
    if card.notes:
        parts.append("<h2 id='notes'>Notes</h2><ul>"
                     + "".join(f"<li>{_e(n)}</li>" for n in card.notes) + "</ul>")
    parts.append(f"<p><small>{_e(d['generated_by'])}, schema {_e(d['schema'])}</small></p>")
    parts.append("</body></html>")
    return "\n".join(parts)


# ------------------------------------------------------------------ PDF


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)) or text


def _box_table(fig: Any, rect: tuple[float, float, float, float], cells: list[list[str]],
               title: str, col_labels: list[str] | None = None,
               row_labels: list[str] | None = None, col_widths: list[float] | None = None,
               fontsize: float = 6.5, align: str = "center") -> Any:
    """A table filling the figure rectangle ``rect`` exactly (fraction of the page)."""
    ax = fig.add_axes(rect)
    ax.axis("off")
    ax.set_title(title, fontsize=7, loc="left", pad=2)
    tb = ax.table(cellText=cells, colLabels=col_labels, rowLabels=row_labels,
                  colWidths=col_widths, cellLoc=align, bbox=(0.0 if row_labels is None else 0.07,
                                                             0.0, 1.0 if row_labels is None
                                                             else 0.93, 1.0))
    tb.auto_set_font_size(False)
    tb.set_fontsize(fontsize)
    return tb


def _pdf_page(card: DeviationCard) -> Any:
    """One A4 page: header, curve, both cards, A–E, limits, the optional sections, notes."""
    Figure = _figure_module()
    fig = Figure(figsize=(8.27, 11.69))  # A4 portrait, inches
    k = card.options.band_sigmas
    d = card.to_dict()
    title = "Compass deviation card" + (f" — {card.aircraft}" if card.aircraft else "")
    fig.text(0.05, 0.975, title, fontsize=14, weight="bold", va="top")
    fig.text(0.05, 0.950, _wrap("Sign convention: " + SIGN_CONVENTION, 150), fontsize=6.5,
             va="top", bbox={"facecolor": "#fff7d6", "edgecolor": "#e0c060", "pad": 2})
    y = 0.922
    for name, value in _site_rows(card):
        fig.text(0.05, y, f"{name}:", fontsize=7, va="top", weight="bold")
        fig.text(0.36, y, value[:110], fontsize=7, va="top")
        y -= 0.0125
    overall = "ALL LIMITS PASS" if card.passed else "A LIMIT FAILS"
    fig.text(0.05, y - 0.002, f"{overall}; largest deviation {d['max_abs_deviation_deg']:.2f}°; "
             f"after in-flight compensation within ±{card.residual_max_deg:.2f}° ({k:g}σ)",
             fontsize=8, va="top", weight="bold",
             color="#006000" if card.passed else "#b00000")
    ax = fig.add_axes((0.09, 0.56, 0.86, 0.225))
    _plot_curves(ax, card, small=True)
    ax.tick_params(labelsize=7)
    ax.xaxis.label.set_size(7)
    ax.yaxis.label.set_size(7)
    top = 0.51
    for cc in sorted(card.cards, key=lambda c: c.step_deg):
        cells = [[f"{r.for_deg:03.0f}" for r in cc.rows],
                 [f"{r.steer_deg:05.1f}" for r in cc.rows],
                 [f"{r.deviation_deg:+.1f}" for r in cc.rows]]
        _box_table(fig, (0.05, top - 0.042, 0.9, 0.042), cells,
                   f"correction card, {cc.step_deg:g}° steps: to fly FOR (magnetic), steer STEER "
                   "(compass)", row_labels=["FOR", "STEER", "dev."], fontsize=7)
        top -= 0.062
    t = card.terms
    rows = [[n, f"{t.value_deg[i]:+.3f}", f"{t.sigma_deg[i]:.3f}", f"{t.closed_form_deg[i]:+.3f}"]
            for i, n in enumerate("ABCDE")]
    _box_table(fig, (0.05, top - 0.08, 0.40, 0.08), rows, "coefficients A–E, deg",
               col_labels=["", "exact (LS)", "σ", "closed form"])
    side = []
    if card.swing is not None:
        s = card.swing
        side.append(f"Ground swing {s.fit.swing.source}: {s.z.size} headings, residual σ "
                    f"{s.fit.residual_sigma_deg:.3f}°; against the in-flight curve χ² "
                    f"{s.chi2:.2f}, p {s.p_value:.3g}: {'agree' if s.agree else 'DISAGREE'}")
    if card.drift is not None:
        dr = card.drift
        side.append(f"Drift vs {dr.previous.source}: largest change {dr.max_change_deg:+.2f} ± "
                    f"{dr.max_change_sigma_deg:.2f}° at {dr.max_change_at_deg:.0f}°, p "
                    f"{dr.p_value:.3g}: {dr.verdict.value}; new swing warranted: "
                    f"{'YES' if dr.swing_warranted else 'no'}")
    if card.interference is not None:
        for sc in card.interference.checks:
            side.append(f"Load at {sc.step.time_s:.0f} s: step H {sc.horizontal_nT:.0f}±"
                        f"{sc.horizontal_sigma_nT:.0f} nT, V {sc.vertical_nT:.0f}±"
                        f"{sc.vertical_sigma_nT:.0f} nT, heading {sc.heading_effect_deg:+.2f}±"
                        f"{sc.heading_effect_sigma_deg:.2f}°: {'pass' if sc.passed else 'FAIL'}"
                        f"{'; placard' if sc.placard else ''}")
    yy = top - 0.004
    for line in side[:6]:
        text = _wrap(line, 80)
        fig.text(0.49, yy, text, fontsize=6, va="top")
        yy -= 0.0105 * (text.count("\n") + 1) + 0.004
    top = min(top - 0.105, yy - 0.02)
    rows = []
    for lc in card.limits:
        lim, val = _limit_value(lc)
        rows.append([lc.name[:70], lc.reference[:52], lim, val, "pass" if lc.passed else "FAIL"])
    room = max(top - 0.09, 0.05)
    shown = rows[: max(int(room / 0.0125) - 1, 1)]
    h = 0.0125 * (len(shown) + 1)
    tb = _box_table(fig, (0.05, top - h, 0.9, h), shown,
                    "limits (each value includes its band)" + (
                        "" if len(shown) == len(rows) else
                        f" — {len(rows) - len(shown)} more in the JSON/HTML card"),
                    col_labels=["check", "reference", "limit", "value", "verdict"],
                    col_widths=[0.42, 0.34, 0.08, 0.08, 0.08], fontsize=6, align="left")
    for (r, col), cell in tb.get_celld().items():
        if r > 0 and col == 4:
            cell.get_text().set_color("#006000" if shown[r - 1][4] == "pass" else "#b00000")
    yn = top - h - 0.01
    for note in card.notes:
        text = "• " + _wrap(note, 170)
        if yn < 0.03:
            break
        fig.text(0.05, yn, text, fontsize=5.5, va="top")
        yn -= 0.0095 * (text.count("\n") + 1) + 0.003
    fig.text(0.05, 0.008, f"{d['generated_by']}, schema {d['schema']}", fontsize=5)
    return fig


def write_pdf(cards: DeviationCard | Sequence[DeviationCard], path: str | Path) -> Path:
    """Write a printable PDF, one A4 page per card.

    Parameters
    ----------
    cards : DeviationCard or sequence of them
    path : str or Path
        Output ``.pdf``.
    """
    from matplotlib import rc_context
    from matplotlib.backends.backend_pdf import PdfPages

    seq = [cards] if isinstance(cards, DeviationCard) else list(cards)
    if not seq:
        raise CardError("write_pdf: no card to write")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with rc_context({"pdf.fonttype": 42}), PdfPages(out) as pdf:
        for c in seq:
            pdf.savefig(_pdf_page(c))
        info = pdf.infodict()
        info["Title"] = "Compass deviation card"
        info["Subject"] = SIGN_CONVENTION
    return out


def _finite(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (strict JSON has no NaN/inf)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def write_card(card: DeviationCard, path: str | Path) -> Path:
    """Write a card as ``.json``, ``.html`` or ``.pdf`` (chosen by the extension)."""
    fmt = output_format(path)
    out = Path(path)
    if fmt is OutputFormat.PDF:
        return write_pdf(card, out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt is OutputFormat.JSON:
        out.write_text(json.dumps(_finite(card.to_dict()), indent=1, allow_nan=False),
                       encoding="utf-8")
    else:
        out.write_text(render_html(card), encoding="utf-8")
    return out
