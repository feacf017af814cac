"""What every part of the fleet shares.

Panorama geometry (:mod:`fleet.panorama`), configuration loading
(:mod:`fleet.config`), the map database format (:mod:`fleet.mapdb`) and the
``vgm`` command line (:mod:`fleet.cli`). Later: the wire protocol, key
expressions, Zenoh session helpers and MCAP schemas.

``fleet`` imports none of the other packages; the CLI reaches each package's
entry point lazily, inside its subcommand.
"""

__version__ = "0.1.0"
