"""Visual encoders of the controlled swaps behind one interface (`Encoder`), and their registry."""

from robot_dift.encoders.base import Encoder, EncoderConfig, EncoderOutput
from robot_dift.encoders.registry import (
    ENCODERS,
    EncoderSpec,
    build_encoder,
    export_config,
    export_extras,
    get_spec,
    load_encoder,
)

__all__ = [
    "ENCODERS",
    "Encoder",
    "EncoderConfig",
    "EncoderOutput",
    "EncoderSpec",
    "build_encoder",
    "export_config",
    "export_extras",
    "get_spec",
    "load_encoder",
]
