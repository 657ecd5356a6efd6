"""The bench's human-readable tables."""

from __future__ import annotations

import math


def format_section(name: str, res: dict) -> str:
    """Return a human-readable table of one bench section."""
    lines = [f"== {name}"]
    for k, v in res.items():
        if isinstance(v, dict) and "p50" in v:
            u = v["unit"]
            lines.append(f"  {k:44s} p50 {v['p50']:10.3f} {u}  p90 {v['p90']:10.3f}  p99 {v['p99']:10.3f}  "
                         f"max {v['max']:10.3f}  (n={v['n']})")
        elif isinstance(v, dict) and any(isinstance(x, dict) for x in v.values()):
            lines.extend("  " + ln for ln in format_section(k, v).splitlines())
        elif isinstance(v, float):
            lines.append(f"  {k:44s} {v:.4g}" if math.isfinite(v) else f"  {k:44s} {v}")
        else:
            lines.append(f"  {k:44s} {v}")
    return "\n".join(lines)

