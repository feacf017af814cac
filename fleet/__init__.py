"""What every part of the fleet shares.

Panorama geometry (:mod:`fleet.panorama`), configuration loading
(:mod:`fleet.config`), the map database format (:mod:`fleet.mapdb`), the query
types (:mod:`fleet.query`), the wire protocol (:mod:`fleet.wire`), the service's time contract
(:mod:`fleet.service_time`: deadlines, admission, the load replies carry), key expressions
and Zenoh session helpers (:mod:`fleet.net`), the client robots ask with
(:mod:`fleet.client`), MCAP logs, written and read (:mod:`fleet.logs`), ROS 2 over Zenoh
as rmw_zenoh speaks it (:mod:`fleet.ros2`: keys, attachments, liveliness, CDR), work split over
the CPU cores (:mod:`fleet.parallel`), and the ``vgm``
entry point (:mod:`fleet.cli`) with the base's own commands (:mod:`fleet.commands`).

``fleet`` imports none of the other packages: ``vgm`` finds each package's ``commands``
module through the ``vgm.commands`` entry points (docs/architecture.md).
"""

__version__ = "0.1.0"
