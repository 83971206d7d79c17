"""The protocol in the terminal: the rich twin of protocol.txt, tables and coloured verdicts.

Every piece of user text (names, paths, notes, warnings) is escaped, so that a "[frame]" in a
message is printed as written and never read as rich markup.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from graphcal.io.calibration_json import result_json
from graphcal.protocol import (
    NOISE_TITLE,
    format_vector,
    header_rows,
    noise_rows,
    other_settings_rows,
    results_rows,
    scanner_rows,
    sigma_origin,
    spinning_lines,
)
from graphcal.result import ANGLES, CalibrationResult


def render_protocol(result: CalibrationResult | Mapping[str, Any], console: Any) -> None:
    """Print the protocol to a rich Console with tables (the terminal twin of protocol.txt)."""
    from rich.markup import escape
    from rich.table import Table

    data = result_json(result) if isinstance(result, CalibrationResult) else result
    colors = {"determined": "green", "weak": "yellow", "not determined": "red"}

    def kv_table(title: str, rows: list[tuple[str, str]]) -> Table:
        table = Table(title=title, show_header=False, title_justify="left", box=None)
        table.add_column(style="bold")
        table.add_column()
        for label, value in rows:
            table.add_row(escape(label), escape(value))
        return table

    console.print(kv_table("Adjustment protocol", header_rows(data)))
    other = other_settings_rows(data)
    if other:
        console.print(kv_table("Other settings", other))
    console.print(kv_table("Calculation results", results_rows(data)))
    if isinstance(data.get("noise_model"), dict):
        console.print(kv_table(NOISE_TITLE, noise_rows(data["noise_model"])))
    for name, s in (data.get("scanners") or {}).items():
        state = "estimated" if s.get("estimated", True) else "held"
        table = Table(title=escape(f"Scanner {name} ({state})"), title_justify="left")
        for column in ("Angle", "Value [deg]", "1-sigma [deg]", "Nominal [deg]", "Prior [deg]"):
            table.add_column(escape(column), justify="left" if column == "Angle" else "right")
        table.add_column("Observability")
        for row in scanner_rows(s):
            color = colors.get(row[-1], "white")
            table.add_row(*row[:-1], f"[{color}]{escape(row[-1])}[/{color}]")
        console.print(table)
        lever = format_vector(s.get("lever_arm_m"), "{:+.4f}")
        origin = sigma_origin(s)
        if origin:
            console.print(escape(f"  {origin}"), highlight=False)
        console.print(escape(f"  Lever arm [m]: {lever}"), highlight=False)
        for line in spinning_lines(s):  # a spinning lidar: R_bs, clock offset, the hand-eye peer
            console.print(escape(line), highlight=False)
        obs = s.get("observability") or {}
        for angle in ANGLES:
            note = (obs.get(angle) or {}).get("note")
            if note:
                console.print(f"  [dim]{escape(f'{angle}: {note}')}[/dim]", highlight=False)
    for warning in data.get("warnings") or []:
        console.print(f"[yellow]warning:[/yellow] {escape(str(warning))}", highlight=False)

