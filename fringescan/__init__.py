"""fringescan: 3D shape measurement by fringe projection.

The repository's top-level folders are installed as sub-packages:
``fringescan.processing`` (pure algorithms), ``fringescan.devices`` (hardware
interfaces and the virtual rig), ``fringescan.plugins`` (the processing graph)
and ``fringescan.app`` (the command line and, later, the desktop application).
"""

__version__ = "0.1.0"
