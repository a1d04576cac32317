"""Put the fast latent encoder into a trained Robot-DIFT policy, without retraining anything.

    robot-dift swap-latent-encoder --policy runs/s2/policy --latent-encoder runs/taesd --out runs/s2/policy_tiny

The Student, S2-FPN, readout and head stay as trained (on the VAE's latents); only what makes z0 changes:
`latent_encoder = "tiny"`, with the encoder's folder copied into the new policy's `encoder/latent_encoder/`.
The result loads, evaluates, serves and exports like any policy. Whether the Student needs fine-tuning on
the new latents (Stage I with `latent_encoder = "tiny"`) is then a measurement: evaluate both policies on the
same layouts (docs/deployment.md).
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def has_latent_encoder(name: str) -> bool:
    """Whether a registry encoder makes z0 with a swappable latent encoder (its spec's `latent_swap`)."""
    from robot_dift.encoders import ENCODERS  # lazy: keeps the CLI's --help free of torch

    spec = ENCODERS.get(name)
    return spec is not None and spec.latent_swap


def swap_latent_encoder(
    policy: str | os.PathLike,
    latent_encoder: str | os.PathLike,
    out: str | os.PathLike,
    overwrite: bool = False,
) -> Path:
    """A copy of the saved `policy` whose encoder makes z0 with the tiny encoder at `latent_encoder` (a
    `distill-latent-encoder` run, an AutoencoderTiny folder or hub id); returns `out`."""
    from robot_dift.hub import resolve_source
    from robot_dift.policy import load_policy  # lazy: keeps the CLI's --help free of torch
    from robot_dift.policy.policy import ENCODER_DIR, POLICY_CONFIG

    path = resolve_source(policy, "policy")
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    if not (path / POLICY_CONFIG).is_file():
        raise FileNotFoundError(f"{str(policy)!r} is not a saved policy: missing {POLICY_CONFIG}")
    encoder = json.loads((path / POLICY_CONFIG).read_text())["encoder"]
    if not has_latent_encoder(encoder.get("name")):
        from robot_dift.encoders import ENCODERS  # lazy: keeps the CLI's --help free of torch

        capable = [n for n in ENCODERS if has_latent_encoder(n)]
        raise ValueError(
            f"{policy}: encoder {encoder.get('name')!r} has no latent encoder to swap; only {', '.join(capable)}"
        )
    if encoder.get("latent_encoder") == "tiny":
        raise ValueError(f"{policy}: its encoder already makes z0 with a tiny latent encoder")
    swapped = {
        **encoder,
        "source": str(path / ENCODER_DIR),
        "latent_encoder": "tiny",
        "latent_encoder_source": str(latent_encoder),
    }
    return load_policy(path, encoder=swapped).save_pretrained(out)
