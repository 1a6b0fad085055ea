"""DHI (Deeply Hatch It): the daemon, its protocol, and the models it serves."""

__version__ = "0.1.0"
