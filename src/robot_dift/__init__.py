"""Robot-DIFT: correspondence-sensitive diffusion features for contact-rich robot manipulation."""

from robot_dift.policy import register_policy_kind

__version__ = "0.1.0"

# the package root wires the layers' plugins (tests/test_architecture.py): a saved VLA folder is a policy
# kind of its own, loaded by robot_dift.vla (imported only when such a folder is opened)
register_policy_kind("vla_config.json", "robot_dift.vla.model:VLAPolicy.from_pretrained")
