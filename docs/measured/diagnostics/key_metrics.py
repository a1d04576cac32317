"""The per-source metrics docs/diagnostics.md tabulates, from a `diagnose all` folder (no number by hand).

python docs/measured/diagnostics/key_metrics.py docs/measured/diagnostics/cpu-grid-seed0-steps [SOURCE ...]
"""

import json
import sys
from pathlib import Path

folder = Path(sys.argv[1])
kinds = {
    k: json.loads((folder / f"{k}.json").read_text())["encoders"]
    for k in ("sensitivity", "correspondence", "perturbation", "cka", "entropy", "caption", "attention")
}
sources = sys.argv[2:] or list(kinds["sensitivity"])
metrics = [
    ("sensitivity", "intra_similarity", "intra-object similarity"),
    ("correspondence", "pck@2", "PCK@2"),
    ("correspondence", "pck@4", "PCK@4"),
    ("correspondence", "median_error_px", "median error px"),
    ("perturbation", "probe_error_mm", "probe error mm"),
    ("perturbation", "obj_change@5mm", "object change 5 mm"),
    ("perturbation", "bg_change@5mm", "background change 5 mm"),
    ("cka", "cka_to_fused_min", "CKA fused-raw min"),
    ("cka", "cka_to_fused_max", "CKA fused-raw max"),
    ("entropy", "entropy_norm", "entropy (norm)"),
    ("caption", "rel_change_empty", "caption change, empty"),
    ("attention", "object_lift", "attention object lift"),
]
print("| metric | " + " | ".join(sources) + " |")
print("|---|" + "---|" * len(sources))
for kind, key, label in metrics:
    row = []
    for s in sources:
        v = kinds[kind].get(s, {}).get(key)
        row.append("-" if v is None else f"{v:.3f}")
    print(f"| {label} | " + " | ".join(row) + " |")
