"""Print a run's validation curve (from RUN_DIR/history.json) as a Markdown table.

    python scripts/history_table.py runs/ihn-1s
"""

import json
import sys
from pathlib import Path


def main(run_dir: str) -> None:
    history = json.loads((Path(run_dir) / "history.json").read_text())
    print("| step | pairs seen | val MACE (px) | train loss (running) | pairs/s | train time (s) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for h in history:
        if "val_mace" not in h:
            continue
        print(f"| {h['step']} | {h['pairs']} | {h['val_mace']:.3f} | {h.get('loss', '')} | "
              f"{h.get('pairs_per_s', '')} | {h.get('elapsed_s', '')} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/ihn-1s")
