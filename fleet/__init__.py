"""omnifleet: second-order consensus formation control under delay and noise.

Layers, lowest first (docs/architecture.md): config < control < analysis < report,
security < net < recording < runtime < ops < cli; each imports only those below it.
"""

__version__ = "0.1.0"
