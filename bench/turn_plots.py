"""Tables and error CDFs of `vgm eval --turn` / `--cameras` reports made where matplotlib is missing (the GPU image).

    python bench/turn_plots.py OUT_DIR        # every OUT_DIR/*/turn-report.json -> turn-tables.md, turn-error-cdf.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_fleet import plot_turn_cdf, turn_table  # noqa: E402


def main(folder: Path) -> None:
    for report in sorted(Path(folder).glob("*/turn-report.json")):
        maps = json.loads(report.read_text())["maps"]
        (report.parent / "turn-tables.md").write_text(turn_table(maps))
        plot_turn_cdf(maps, report.parent / "turn-error-cdf.png")
        print(f"## {report.parent.name}\n\n{turn_table(maps)}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
