"""Robot-DIFT: correspondence-sensitive diffusion features for contact-rich robot manipulation."""

__version__ = "0.1.0"
