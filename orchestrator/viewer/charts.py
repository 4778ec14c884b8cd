"""The viewer's comparison chart: success by mode for one or more evaluations, as an
SVG drawn from numbers alone (pure: no I/O, no plotting library, so a page embeds it
and a test reads it)."""

from __future__ import annotations

from html import escape

PALETTE = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c")
WIDTH, HEIGHT = 760, 320
LEFT, RIGHT, TOP, BOTTOM = 48, 16, 28, 64


def success_chart_svg(series: list[tuple[str, dict[str, float]]], title: str = "success by mode (%)") -> str:
    """Grouped bars: one group per mode (every mode any evaluation ran), one bar per
    evaluation in ``series`` (label, {mode: success %}), a legend of the labels."""
    modes = sorted({mode for _, by_mode in series for mode in by_mode})
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
             f'viewBox="0 0 {WIDTH} {HEIGHT}" role="img" aria-label="{escape(title)}" '
             'font-family="sans-serif" font-size="11">',
             f'<text x="{LEFT}" y="16" font-size="13">{escape(title)}</text>']
    plot_w, plot_h = WIDTH - LEFT - RIGHT, HEIGHT - TOP - BOTTOM
    for pct in (0, 25, 50, 75, 100):  # the grid
        y = TOP + plot_h * (1 - pct / 100)
        parts.append(f'<line x1="{LEFT}" y1="{y:.1f}" x2="{WIDTH - RIGHT}" y2="{y:.1f}" stroke="#ddd"/>')
        parts.append(f'<text x="{LEFT - 6}" y="{y + 4:.1f}" text-anchor="end">{pct}</text>')
    if not modes:
        parts.append(f'<text x="{LEFT + plot_w / 2}" y="{TOP + plot_h / 2}" text-anchor="middle">'
                     'no finished episodes yet</text></svg>')
        return "".join(parts)
    group_w = plot_w / len(modes)
    bar_w = max(2.0, min(28.0, group_w * 0.8 / max(1, len(series))))
    for m, mode in enumerate(modes):
        x0 = LEFT + m * group_w + (group_w - bar_w * len(series)) / 2
        for s, (label, by_mode) in enumerate(series):
            if mode not in by_mode:
                continue
            value = max(0.0, min(100.0, float(by_mode[mode])))
            h = plot_h * value / 100
            x, y = x0 + s * bar_w, TOP + plot_h - h
            color = PALETTE[s % len(PALETTE)]
            parts.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{bar_w - 1:.1f}" height="{h:.1f}" fill="{color}">'
                         f'<title>{escape(label)} {escape(mode)}: {value:.1f} %</title></rect>')
            parts.append(f'<text x="{x + bar_w / 2:.1f}" y="{y - 3:.1f}" text-anchor="middle" font-size="9">'
                         f'{value:.0f}</text>')
        parts.append(f'<text x="{LEFT + (m + 0.5) * group_w:.1f}" y="{TOP + plot_h + 14}" '
                     f'text-anchor="middle">{escape(mode)}</text>')
    for s, (label, _) in enumerate(series):  # the legend, under the axis
        x, y = LEFT + (s % 3) * (plot_w / 3), TOP + plot_h + 32 + (s // 3) * 14
        parts.append(f'<rect x="{x:.1f}" y="{y - 9}" width="10" height="10" fill="{PALETTE[s % len(PALETTE)]}"/>')
        parts.append(f'<text x="{x + 14:.1f}" y="{y}">{escape(label[:48])}</text>')
    parts.append("</svg>")
    return "".join(parts)
