"""The table of ``bench_obs_denoisers.py``'s results (one JSON per task, data source, window
and ADM learning rate):

python benchmarks/experiments/obs_denoisers_table.py benchmarks/results/obs_denoisers
python benchmarks/experiments/obs_denoisers_table.py benchmarks/results/obs_denoisers_history
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def table(folder: Path) -> str:
    lines = [
        "| task | data | noisy 1 - R^2 | denoiser | MSE ratio | SURE ratio | information ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in sorted(folder.glob("*.json")):
        run = json.loads(path.read_text())
        data = "random policy" if run["policy"] == "random" else "sac_encoder's policy"
        data += f", window {run['window']}" if run["window"] != 4 else ""
        lr = run.get("adm_lr", 1e-3)
        width, batch = run.get("adm_hidden", 256), run.get("adm_batch", 256)
        updates = run.get("adm_updates", run["updates"])
        adm = f", lr {lr:g}" if lr != 1e-3 else ""
        adm += f", width {width}" if width != 256 else ""
        adm += f", batch {batch}" if batch != 256 else ""
        adm += f", {updates} updates" if updates != run["updates"] else ""
        for row in run["rows"]:
            name = row["denoiser"]
            name = name.replace("adm", "adm" + adm, 1) if name.startswith("adm") else name
            lines.append(
                f"| {run['task']} | {data} | {run['noisy_unexplained']:.3f} | {name} "
                f"| {row['mse_ratio']:.3f} | {row['sure_ratio']:.3f} "
                f"| {row['information_ratio']:.3f} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(Path(sys.argv[1])))
