"""Correspondence diagnostics with simulator ground truth (paper Sec. 4.1 / Fig. 3, appendix Figs. S6, S7).

    robot-dift diagnose correspondence --encoders encoder:dift,policy:runs/x/policy --out diag/
    robot-dift diagnose correlate --grid runs/grid/reports/cpu-table1 --diagnostics diag/ --map ARM=SOURCE ...

One module per kind, each with `run(sources, config) -> dict` and `plot(result, path)`:

| kind           | module            | what it measures                                                   |
|----------------|-------------------|--------------------------------------------------------------------|
| sensitivity    | sensitivity.py    | cosine among 5 object-surface points, within and across 2 scenes   |
| cka            | spatial.py        | linear CKA fused vs raw maps, and across encoders                  |
| entropy        | spatial.py        | spatial entropy of the channel-energy map                          |
| energy         | spatial.py        | peak-to-mean energy; energy cosine across encoders                 |
| caption        | caption.py        | feature / action change under empty and wrong instructions         |
| attention      | attention.py      | language-readout attention maps (PNG grid) and mass on the object  |
| correspondence | correspondence.py | nearest-neighbour matching vs true projections: PCK@1/2/4 px       |
| perturbation   | perturbation.py   | feature change on object vs background per mm / degree; ridge probe |

Ground truth lives in `groundtruth.py` (MetaWorld scenes), the metric functions in `metrics.py`,
the feature sources (pixels, random, and any registry encoder, encoder export or saved policy) in
`features.py`, the correlation with a comparison grid's closed-loop success in `correlate.py`.
The package uses sim/, encoders/, readout/ and policy/ only. docs/diagnostics.md explains each kind.
"""

from __future__ import annotations

import importlib

# kind -> (module, run function, plot function); each module also has HEADLINE (metric names)
KINDS: dict[str, tuple[str, str, str]] = {
    "sensitivity": ("robot_dift.diagnose.sensitivity", "run", "plot"),
    "cka": ("robot_dift.diagnose.spatial", "run_cka", "plot"),
    "entropy": ("robot_dift.diagnose.spatial", "run_entropy", "plot"),
    "energy": ("robot_dift.diagnose.spatial", "run_energy", "plot"),
    "caption": ("robot_dift.diagnose.caption", "run", "plot"),
    "attention": ("robot_dift.diagnose.attention", "run", "plot"),
    "correspondence": ("robot_dift.diagnose.correspondence", "run", "plot"),
    "perturbation": ("robot_dift.diagnose.perturbation", "run", "plot"),
}


def kind_functions(kind: str):
    """(run, plot, headline metric names) of a kind; ValueError naming the valid kinds."""

    if kind not in KINDS:
        raise ValueError(f"unknown diagnostic kind {kind!r}; choose from {', '.join(KINDS)} or 'all'")
    module_name, run_name, plot_name = KINDS[kind]
    module = importlib.import_module(module_name)
    headline = module.HEADLINE[kind] if isinstance(module.HEADLINE, dict) else module.HEADLINE
    return getattr(module, run_name), getattr(module, plot_name), headline
