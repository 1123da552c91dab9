"""The human diagnosis report: one self-contained HTML page (figures as
embedded PNG, no network), written beside ``report.json``."""

from __future__ import annotations

import base64
import html
import io
import json
from typing import Any

import numpy as np

from ..physics.effects import CATALOGUE


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _figures(d: Any) -> dict[str, str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is optional
        return {}
    f = d.figures
    data = f.get("data")
    if data is None:
        return {}
    rig = data.rig
    out = {}
    before = np.asarray(d.locate["map_sigma"])
    after = np.asarray(f["after_map"])
    pos = rig.sensor_positions
    fig, axes = plt.subplots(2, 3, figsize=(11, 6.5))
    vmax = max(float(before.max()), 1.0)
    for row, (m, title) in enumerate(((before, "before"), (after, "after"))):
        for a in range(3):
            ax = axes[row, a]
            sc = ax.scatter(
                pos[:, 0],
                pos[:, 1],
                c=np.log10(np.maximum(m[:, a], 1e-2)),
                s=260,
                cmap="magma",
                vmin=-0.5,
                vmax=np.log10(vmax),
            )
            for i, (x, y) in enumerate(pos[:, :2]):
                ax.text(
                    x,
                    y,
                    f"{m[i, a]:.0f}" if m[i, a] >= 10 else f"{m[i, a]:.1f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if m[i, a] < vmax / 3 else "k",
                )
            ax.set_title(f"{title}, axis {'xyz'[a]}", fontsize=10)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle("RMS residual per sensor, in noise sigmas (array seen from above)", fontsize=11)
    fig.colorbar(sc, ax=axes, label="log10 sigma")
    out["maps"] = _png(fig)
    dist = f["before_z"]["_dist"]
    mag = f["before_z"]["_mag"]
    final = f["final_pred"]
    mag_after = np.sqrt(np.nansum(np.where(data.w > 0, final - data.mean, 0.0) ** 2, axis=2))
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ax.loglog(dist.ravel(), np.maximum(mag.ravel(), 1e-3), ".", ms=2, alpha=0.4, label="before")
    ax.loglog(dist.ravel(), np.maximum(mag_after.ravel(), 1e-3), ".", ms=2, alpha=0.4, label="after")
    ax.axhline(
        float(np.median(data.sigma)) / np.sqrt(np.median(data.n_rep)),
        color="k",
        lw=0.8,
        ls="--",
        label="noise of a configuration mean",
    )
    ax.set_xlabel("magnet-sensor distance (mm)")
    ax.set_ylabel("|measured - model| (uT)")
    ax.legend(fontsize=8)
    ax.set_title(f"residual vs distance (fall-off exponent {d.locate['falloff_exponent']:.1f})", fontsize=9)
    out["distance"] = _png(fig)
    if d.localization:
        loc = d.localization
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.bar(["before", "after"], [loc["before"]["pos_mm"], loc["after"]["pos_mm"]], color=["#c44", "#4a4"])
        ax.axhline(loc.get("crb_pos_mm", 0), color="k", ls="--", lw=0.8, label="Cramer-Rao bound")
        ax.set_ylabel("mean position error (mm)")
        ax.set_title("held-out localisation", fontsize=9)
        ax.legend(fontsize=8)
        out["localization"] = _png(fig)
    return out


def _evidence(e: dict[str, Any]) -> str:
    """The evidence cell of an effect: ΔBIC, or how many readings reached the rail."""
    ev = e["evidence"]
    if "clipped_readings" in ev:
        top = float(e["params"].get("range_uT", 0))
        low = f"{float(ev['lowest_rail_uT']):.0f} to " if "lowest_rail_uT" in ev else ""
        return f"{ev['clipped_readings']:.0f} readings at &plusmn;{low}{top:.0f} uT"
    return f"&Delta;BIC {ev.get('delta_bic', 0):.0f}"


def _left_out(name: str) -> str:
    """What physics a catalogue term stands for, in plain language ("" for an unknown name)."""
    cls = CATALOGUE.get(name)
    return cls.what_was_left_out() if cls is not None else ""


def _effect_rows(d: Any) -> str:
    """One table row per effect found, with what physics was left out (from its catalogue class)."""
    out = []
    for e in d.effects:
        left_out = _left_out(e["name"])
        out.append(
            f"<tr><td>{html.escape(e['name'])}</td><td>{html.escape(left_out)}</td><td>{_evidence(e)}</td>"
            f"<td>{e['evidence'].get('rms_drop_uT', 0):.3f}</td><td>{html.escape(str(e['sensors'] or 'all'))}</td>"
            f"<td><code>{html.escape(json.dumps(e['params'])[:300])}</code></td></tr>"
        )
    return "".join(out)


def _fit_html(d: Any) -> str:
    """The fit figures, each RMS labelled: per reading, and of the configuration means."""
    b, a = d.before, d.after
    n = a.get("repeats_per_config", 1.0)
    return (
        f"<p>RMS per reading {b['rms_uT']:.3f} &rarr; {a['rms_uT']:.3f} uT (the noise floor is "
        f"{d.noise_floor_uT:.3f} uT per reading); RMS of the configuration means "
        f"{b.get('rms_uT_config_means', b['rms_uT']):.3f} &rarr; {a.get('rms_uT_config_means', a['rms_uT']):.3f} uT "
        f"(each the mean of {n:.0f} readings: noise alone leaves about "
        f"{d.noise_floor_uT / max(n, 1.0) ** 0.5:.3f} uT); chi2/dof {b['chi2_per_dof']:.2f} &rarr; "
        f"{a['chi2_per_dof']:.2f}.</p>"
    )


def _magnets_html(d: Any) -> str:
    """With K > 1 magnets: what the diagnosis supports and the terms it did not try."""
    k = int(getattr(d, "n_magnets", 1))
    if k <= 1:
        return ""
    names = ", ".join(html.escape(r["name"]) for r in d.not_tried) or "none"
    return (
        f"<p>{k} magnets at once: their fields are summed with their nominal bodies, and only the catalogue "
        f"terms that do not depend on the magnet were tried. Not tried (they describe one magnet): {names}. "
        "No held-out localisation (the calibrated localiser solves one magnet).</p>"
    )


def _not_claimed_html(d: Any) -> str:
    """The accepted terms not claimed (:mod:`.dispersion`): they may be absorbing the unexplained residual."""
    items = getattr(d, "not_claimed", [])
    if not items:
        return ""
    li = "".join(
        f"<li>{html.escape(e['name'])} ({html.escape(_left_out(e['name']))}): {html.escape(e['reason'])}</li>"
        for e in items
    )
    return (
        "<h2>Not claimed: may be absorbing the unexplained residual</h2>"
        "<p>These terms lower the misfit and stay in the calibrated model, but judged against the misfit that "
        f"stays (not the noise) their gain is not significant, so they are not named as physics left out.</p><ul>{li}</ul>"
    )


def html_report(d: Any) -> str:
    """The report page for a :class:`magrs.diagnose.Diagnosis`."""
    figs = _figures(d)
    rows = _effect_rows(d)
    rej = "".join(f"<li>{html.escape(r['name'])}: {html.escape(r['reason'])}</li>" for r in d.rejected)
    conf = ", ".join(" vs ".join(p) for p in d.confounded) or "none"
    un = d.unexplained
    loc = d.localization
    loc_html = ""
    if loc:
        loc_html = (
            f"<p>Held-out localisation ({loc['n_frames']} frames of {loc['n_configs']} configurations left out of the fit): "
            f"position {loc['before']['pos_mm']:.3f} &rarr; {loc['after']['pos_mm']:.3f} mm "
            f"(Cram&eacute;r&ndash;Rao bound {loc['crb_pos_mm']:.3f} mm), orientation {loc['before']['ori_deg']:.3f} "
            f"&rarr; {loc['after']['ori_deg']:.3f} deg.</p>"
        )
    img = "".join(
        f'<figure><img src="data:image/png;base64,{b}" alt="{k}"><figcaption>{k}</figcaption></figure>'
        for k, b in figs.items()
    )
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>magrs diagnosis</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}}td,th{{border-bottom:1px solid #ddd;
padding:4px 8px;text-align:left;vertical-align:top}}code{{font-size:11px}}figure{{display:inline-block;margin:8px}}
img{{max-width:100%}}.bad{{color:#a00}}</style></head><body>
<h1>magrs diagnosis</h1>
<p>Mode: {html.escape(d.mode)}. Noise floor {d.noise_floor_uT:.3f} uT per reading ({html.escape(d.noise_source)}).</p>{_magnets_html(d)}{"".join(f"<p class='gauge'>Not observable: {html.escape(g)}.</p>" for g in d.gauge)}
<h2>Where the mismatch lives</h2><p>{html.escape(d.locate["summary"])}. Clipped readings: {d.locate["clipped_readings"]}.</p>
<h2>Fit</h2>{_fit_html(d)}{loc_html}
<h2>Effects found</h2><table><tr><th>effect</th><th>what physics was left out</th><th>evidence</th>
<th>RMS drop (uT, configuration means)</th><th>sensors</th><th>parameters</th></tr>
{rows}</table><p>Confounded (not separable by these data): {html.escape(conf)}.</p>
<h2>Unexplained</h2><p class="{"bad" if un["significant"] else ""}">{html.escape(un["description"] or "nothing significant left: the residual is consistent with noise")}</p>
{_not_claimed_html(d)}<h2>Candidates not accepted</h2><ul>{rej or "<li>none</li>"}</ul>
<h2>Figures</h2>{img}</body></html>"""
