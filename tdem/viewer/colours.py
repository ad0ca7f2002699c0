"""Colour scales shared by the live viewer, the replay viewer and the legend.

Colours are uint8 RGB. The bond scale is fixed (stress ratio 0 to 1, where 1
is the breaking point) so that colours mean the same thing in every frame and
every run; the speed scale is fixed per session for the same reason.
"""
from __future__ import annotations

import numpy as np

from tdem.regions import REGION_NAMES

# Index = region code (tdem.regions). Cortex green like a stalk
# skin, pith a pale straw; chosen far apart in hue so that a screenshot test
# can tell them apart after the renderer's shading.
REGION_RGB = np.array(
    [
        [150, 150, 160],   # free spheres: neutral grey
        [46, 139, 60],     # cortex: green
        [235, 190, 80],    # pith: straw yellow
    ],
    dtype=np.uint8,
)
PLATEN_RGB = (110, 120, 140)
# Bonds that broke since the last bond update are drawn once in this colour.
FLASH_RGB = np.array([255, 0, 220], dtype=np.uint8)

# Stress ratio scale: blue (unloaded) -> yellow -> red (at the strength).
# Control points of a perceptually ordered ramp (r, g, b at ratio 0, .25, .5, .75, 1).
_BOND_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_BOND_RGB = np.array(
    [
        [49, 54, 149],
        [69, 160, 200],
        [250, 230, 100],
        [245, 120, 40],
        [200, 20, 30],
    ],
    dtype=float,
)

# Speed scale: dark purple (still) -> teal -> yellow (at the scale's top).
_SPEED_STOPS = np.array([0.0, 0.33, 0.66, 1.0])
_SPEED_RGB = np.array(
    [
        [68, 1, 84],
        [49, 104, 142],
        [53, 183, 121],
        [253, 231, 37],
    ],
    dtype=float,
)


def _ramp(x: np.ndarray, stops: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    x = np.clip(np.nan_to_num(np.asarray(x, dtype=float), nan=0.0), stops[0], stops[-1])
    out = np.empty(x.shape + (3,), dtype=np.uint8)
    for c in range(3):
        out[..., c] = np.rint(np.interp(x, stops, rgb[:, c])).astype(np.uint8)
    return out


def bond_ratio_rgb(ratio) -> np.ndarray:
    """Colour of a bond with stress ratio max(sigma/sigma_c, tau/tau_c), clipped to [0, 1]."""
    return _ramp(ratio, _BOND_STOPS, _BOND_RGB)


def speed_rgb(speed_m_per_s, scale_m_per_s: float) -> np.ndarray:
    """Colour of a particle speed on a scale 0..scale_m_per_s (clipped)."""
    scale = float(scale_m_per_s) if scale_m_per_s and scale_m_per_s > 0 else 1.0
    return _ramp(np.asarray(speed_m_per_s, dtype=float) / scale, _SPEED_STOPS, _SPEED_RGB)


def region_rgb(region) -> np.ndarray:
    """Colour of each particle by region code; unknown codes are drawn as free spheres."""
    region = np.asarray(region, dtype=np.int64)
    region = np.where((region >= 0) & (region < len(REGION_RGB)), region, 0)
    return REGION_RGB[region]


def _css(rgb) -> str:
    r, g, b = (int(v) for v in rgb)
    return f"rgb({r},{g},{b})"


def _gradient_css(stops: np.ndarray, rgb: np.ndarray) -> str:
    parts = [f"{_css(c)} {100.0 * s / stops[-1]:.0f}%" for s, c in zip(stops, rgb)]
    return "linear-gradient(to right, " + ", ".join(parts) + ")"


def bond_legend_html() -> str:
    """A legend bar for the bond colour scale (HTML for viser's gui.add_html)."""
    return (
        '<div style="font-size:0.8em;padding:0 0.5em">'
        "<div>bond failure ratio max(&sigma;/&sigma;<sub>c</sub>, &tau;/&tau;<sub>c</sub>, stretch/separation)</div>"
        f'<div style="height:12px;border-radius:3px;background:{_gradient_css(_BOND_STOPS, _BOND_RGB)}"></div>'
        '<div style="display:flex;justify-content:space-between">'
        "<span>0</span><span>0.5</span><span>1 (breaks)</span></div>"
        f'<div><span style="color:{_css(FLASH_RGB)}">&#9632;</span> just broken</div>'
        "</div>"
    )


def speed_legend_html(scale_m_per_s: float) -> str:
    top_mm_s = 1e3 * float(scale_m_per_s)
    return (
        '<div style="font-size:0.8em;padding:0 0.5em">'
        "<div>particle speed</div>"
        f'<div style="height:12px;border-radius:3px;background:{_gradient_css(_SPEED_STOPS, _SPEED_RGB)}"></div>'
        '<div style="display:flex;justify-content:space-between">'
        f"<span>0 mm/s</span><span>&ge; {top_mm_s:.3g} mm/s</span></div>"
        "</div>"
    )


def region_legend_html() -> str:
    items = "".join(
        f'<span style="margin-right:1em"><span style="color:{_css(REGION_RGB[k])}">&#9679;</span> {name}</span>'
        for k, name in sorted(REGION_NAMES.items())
        if name != "free"
    )
    return f'<div style="font-size:0.8em;padding:0 0.5em">{items}</div>'
