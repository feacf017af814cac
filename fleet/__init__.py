"""What every part of the fleet shares.

Panorama geometry (:mod:`fleet.panorama`), configuration loading
(:mod:`fleet.config`), the map database format (:mod:`fleet.mapdb`), the query
types (:mod:`fleet.query`), the wire protocol (:mod:`fleet.wire`), key expressions
and Zenoh session helpers (:mod:`fleet.net`), the client robots ask with
(:mod:`fleet.client`), MCAP logs (:mod:`fleet.logs`) and the ``vgm`` command line
(:mod:`fleet.cli`).

``fleet`` imports none of the other packages; the CLI reaches each package's
entry point lazily, inside its subcommand.
"""

__version__ = "0.1.0"
