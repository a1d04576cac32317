"""Visual encoders of the controlled swaps behind one interface (`Encoder`), and their registry."""

from robot_dift.encoders.base import Encoder, EncoderConfig, EncoderOutput
from robot_dift.encoders.registry import (
    DEFAULT_ENCODER,
    ENCODERS,
    EncoderSpec,
    build_encoder,
    export_config,
    export_extras,
    get_spec,
    load_encoder,
    register_encoder,
    standin_encoder,
)

__all__ = [
    "DEFAULT_ENCODER",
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
    "register_encoder",
    "standin_encoder",
]
