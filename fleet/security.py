"""A secure fleet: Zenoh over mutual TLS, and an access-control list on the router (``vgm secure-config``).

Every process is a Zenoh *client* of one router; the router is the only listener,
speaks only TLS (``transport/link/protocols: ["tls"]``), asks every client for a
certificate signed by the fleet's CA (``enable_mtls``), and filters every message by
who sent it and who it goes to (``access_control``, deny by default). A client's
identity is its certificate's common name, ``<role>-<id>``:

==============  =========================================================================
role            may (and nothing else)
==============  =========================================================================
``robot``       query ``vgm/<fleet>/localize/<id>`` and ``.../scheduler/*/localize/<id>``
                (its own requests only) and get their replies; watch the schedulers'
                liveliness; publish and subscribe ``vgm/<fleet>/robot/<id>/*`` (its own
                pose, camera, odometry, commands)
``scheduler``   serve ``vgm/<fleet>/localize/*`` and its own ``scheduler/<id>/localize/*``;
                query workers' ``match`` and ``info``; publish its own ``stats`` and
                liveliness token; watch workers' liveliness and stats
``worker``      serve only its own ``vgm/<fleet>/worker/<id>/match`` and ``info``; publish its
                own ``stats`` and liveliness token
``simulator``   the simulated world (``vgm sim``): publish every robot's camera, odometry
                and truth; receive every robot's ``cmd_vel``
``monitor``     read only: schedulers' and workers' stats, robots' poses, liveliness
                (``vgm status``, dashboards)
``operator``    ROS 2 only (RViz, the ``ros2`` CLI at the base): see every ROS 2 topic and
                the whole ROS 2 graph of the domain; publish the global ``/initialpose``
                and each robot's ``<ns>/initialpose`` (RViz's "2D Pose Estimate")
==============  =========================================================================

ROS 2 (rmw_zenoh, :mod:`fleet.ros2`) goes through the same router, so it has rules too. Each
robot has a ROS 2 namespace (:func:`fleet.ros2.namespace_of` of its id, ``robot-0`` ->
``/robot_0``, or one given) on a ``ROS_DOMAIN_ID`` ``<d>`` (default 0), and its certificate may,
beside its ``vgm/...`` keys:

* publish, subscribe, serve and call every topic, service and action of its namespace and below
  (``<d>/<ns>/**``: rmw_zenoh's keys are ``<domain>/<fully qualified name>/<type>/<hash>``), with
  the transient-local machinery of those topics (``<d>/<ns>/**/@adv/**``: Zenoh's advanced
  publisher and subscriber, which rmw_zenoh uses for ``TRANSIENT_LOCAL``);
* subscribe to the global ``/initialpose`` (``<d>/initialpose/*/*``), which only an operator may
  publish: a robot's ``/initialpose`` would restart every robot's filter, so no robot may write it;
* declare liveliness tokens (rmw_zenoh's graph, ``@ros2_lv/<d>/<zid>/<node id>/<entity id>/
  <kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``, each name's ``/`` made ``%``)
  only for nodes of its namespace (or below), and for their endpoints only on its own topics and
  services (and a subscription to ``/initialpose``); watch the graph and see only those tokens.

Everything else of the ROS 2 key space is refused: another robot's namespace, global topics
(``/tf``, ``/rosout``, ``/parameter_events``: a robot's rmw_zenoh nodes still run, and those
publications reach no one), a wildcard subscription over the domain. A ROS 2 process of a robot
joins with the robot's client file (``ZENOH_SESSION_CONFIG_URI``); it is a client of the router,
not a peer of the robot's other processes, since the router is where access is checked.

A session without a certificate, or with one from another CA, is refused in the
TLS handshake (and so is plain TCP); a known client that steps outside its role sees its message
dropped by the router (a query gets no reply, a publication reaches nobody, a
queryable receives no query). With ``auth="password"`` the identity is the
``transport/auth/usrpwd`` user name instead (same names; TLS still encrypts and
authenticates the router), for clients that cannot hold a certificate.

:func:`write_secure_configs` writes the router's configuration and one client
configuration per identity; ``dev_certs=True`` also makes a development CA and the
certificates (``cryptography`` package, ``pip install 'panorama-vgm-fleet[secure]'``).
For production, bring your own PKI: put ``ca.pem``, ``router.pem``/``router-key.pem``
and ``<role>-<id>.pem``/``<role>-<id>-key.pem`` (common name ``<role>-<id>``) in the
certificate folder. Every key was checked against zenoh 1.10 (``tests/test_security.py``
loads each written file with ``zenoh.Config.from_file``).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import secrets
from dataclasses import dataclass
from pathlib import Path

from fleet import net

ROLES = ("robot", "scheduler", "worker", "simulator", "monitor", "operator")
# ROS 2 topics outside every robot's namespace that an operator publishes: RViz's "2D Pose Estimate"
# (a robot's would restart every robot's filter). No robot's namespace may hold one.
OPERATOR_GLOBAL_TOPICS = ("/initialpose",)
HINT_TOPIC = "initialpose"  # a robot's own pose hint, relative: in its namespace


@dataclass(frozen=True)
class Identity:
    role: str
    id: str

    def __post_init__(self):
        from fleet.wire import is_valid_name

        if self.role not in ROLES:
            raise ValueError(f"unknown role {self.role!r}; one of {', '.join(ROLES)}")
        if not is_valid_name(self.id):
            raise ValueError(f"{self.role} id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {self.id!r}")

    @property
    def name(self) -> str:
        """This identity's certificate common name, user name and file stem: ``<role>-<id>``.

        (Not ``:``, which ends the user name in a Zenoh password dictionary line.)
        """
        return f"{self.role}-{self.id}"


def identities(*, robots=(), schedulers=(), workers=(), simulators=(), monitors=(), operators=()) -> list[Identity]:
    out = [Identity(role, i) for role, ids in (("robot", robots), ("scheduler", schedulers), ("worker", workers),
                                               ("simulator", simulators), ("monitor", monitors),
                                               ("operator", operators)) for i in ids]
    names = [i.name for i in out]
    if len(set(names)) != len(names):
        raise ValueError(f"an identity is listed twice: {sorted(n for n in names if names.count(n) > 1)}")
    return out


@dataclass(frozen=True)
class Ros2Space:
    """The ROS 2 side of the rules: the ``ROS_DOMAIN_ID`` and each robot's namespace (by robot id)."""

    domain: int
    namespaces: dict


def _inside(name: str, namespace: str) -> bool:
    return name == namespace or name.startswith(namespace + "/")


def ros2_space(robots, *, domain: int = 0, namespaces=None) -> Ros2Space:
    """Each robot's ROS 2 namespace: ``namespaces[id]`` where given, else :func:`fleet.ros2.namespace_of`.

    Raises:
        ValueError: a bad domain or namespace, one given for an id that is not a robot, the root
            ``/``, one that holds an operator's global topic (``/initialpose``), or two robots whose
            namespaces are the same or one inside the other (the outer one would hold the inner's keys).
    """
    from fleet import ros2

    ros2._domain(domain)
    namespaces = dict(namespaces or {})
    unknown = sorted(set(namespaces) - set(robots))
    if unknown:
        raise ValueError(f"a ROS 2 namespace is given for {', '.join(unknown)}, not a robot of this configuration")
    out = {}
    for robot in robots:
        namespace = namespaces[robot] if robot in namespaces else ros2.namespace_of(robot)
        try:
            ros2._namespace(namespace)
        except ValueError as error:
            raise ValueError(f"robot {robot}'s ROS 2 namespace: {error}") from None
        if namespace == "/":
            raise ValueError(f"robot {robot}'s ROS 2 namespace is the root '/': it would hold every topic")
        for topic in OPERATOR_GLOBAL_TOPICS:
            if _inside(topic, namespace):
                raise ValueError(f"robot {robot}'s ROS 2 namespace {namespace!r} holds the operator's {topic}")
        out[robot] = namespace
    for robot, namespace in out.items():
        for other, theirs in out.items():
            if other == robot:
                continue
            if namespace == theirs and robot < other:
                raise ValueError(f"robots {robot} and {other} would share the ROS 2 namespace {namespace!r} "
                                 "(--ros2-namespace ID=/NS gives one of them another)")
            if namespace != theirs and _inside(namespace, theirs):
                raise ValueError(f"robot {robot}'s ROS 2 namespace {namespace!r} is inside robot {other}'s "
                                 f"{theirs!r}: {other} would hold its keys")
    return Ros2Space(domain, out)


def _ros2_keys(domain: int, namespace: str) -> list[str]:
    """rmw_zenoh's keys of every topic, service and action at or under ``namespace``, and those of
    their transient-local machinery (Zenoh's advanced pub/sub suffixes ``<key>/@adv/...``, which a
    ``**`` never matches: a chunk that starts with ``@`` is matched only by itself)."""
    path = str(domain) if namespace == "/" else f"{domain}/{namespace.strip('/')}"
    return [f"{path}/**", f"{path}/**/@adv/**"]


def _ros2_topic(domain: int, topic: str) -> str:
    """The keys of one topic (fully qualified), whatever its type: ``<domain>/<name>/<type>/<hash>``."""
    return f"{domain}/{topic.strip('/')}/*/*"


def _ros2_spaces(namespace: str) -> list[str]:
    """The mangled namespace chunks of ``namespace`` and, but for the root's, those below it."""
    from fleet import ros2

    mangled = ros2._mangle(namespace)
    return [mangled] if namespace == "/" else [mangled, f"{mangled}%$*"]


def _ros2_node_tokens(domain: int, namespace: str) -> list[str]:
    """Liveliness tokens (rmw_zenoh's graph) of the nodes in ``namespace``: 9 chunks (:mod:`fleet.ros2`)."""
    return [f"@ros2_lv/{domain}/*/*/*/NN/*/{space}/*" for space in _ros2_spaces(namespace)]


def _ros2_endpoint_tokens(domain: int, namespace: str, kind: str, topics) -> list[str]:
    """Liveliness tokens of the endpoints of ``kind`` (``MP``, ``MS``, ``SS``, ``SC``; ``*`` any) of the
    nodes in ``namespace`` on ``topics`` (mangled topic chunks, ``$*`` allowed): 13 chunks, the Zenoh id,
    node id and entity id any, then the topic's type, hash and QoS any."""
    return [f"@ros2_lv/{domain}/*/*/*/{kind}/*/{space}/*/{topic}/*/*/*"
            for space in _ros2_spaces(namespace) for topic in topics]


def _ros2_grants(who: Identity, space: Ros2Space) -> list[tuple[str, list[str], list[str]]]:
    """The ROS 2 part of :func:`_grants` (see the module doc): a robot's namespace, the operator's view."""
    from fleet import ros2

    d = space.domain
    graph = [f"@ros2_lv/{d}/**"]  # what rmw_zenoh watches and asks: the whole domain's graph
    global_hints = [_ros2_topic(d, topic) for topic in OPERATOR_GLOBAL_TOPICS]
    if who.role == "robot":
        namespace = space.namespaces[who.id]
        topics = _ros2_keys(d, namespace)
        machinery = topics[1:]
        tokens = (_ros2_node_tokens(d, namespace) +
                  _ros2_endpoint_tokens(d, namespace, "*", [f"{ros2._mangle(namespace)}%$*"]) +
                  _ros2_endpoint_tokens(d, namespace, "MS", [ros2._mangle(t) for t in OPERATOR_GLOBAL_TOPICS]))
        return [("ingress", ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply"], topics),
                ("egress", ["put", "delete", "query", "reply"], topics),
                ("ingress", ["declare_subscriber"], global_hints),
                ("egress", ["put"], global_hints),
                ("ingress", ["liveliness_token"], tokens + machinery),
                ("ingress", ["declare_liveliness_subscriber", "liveliness_query"], graph + machinery),
                ("egress", ["liveliness_token"], tokens + machinery)]
    if who.role == "operator":  # its nodes in the root namespace (RViz's, the ros2 CLI's)
        hint_topics = [*OPERATOR_GLOBAL_TOPICS] + [ros2.qualify(ns, HINT_TOPIC) for ns in space.namespaces.values()]
        reads = _ros2_keys(d, "/")
        machinery = reads[1:]
        tokens = (_ros2_node_tokens(d, "/") + _ros2_endpoint_tokens(d, "/", "MS", ["*"]) +
                  _ros2_endpoint_tokens(d, "/", "MP", [ros2._mangle(t) for t in hint_topics]))
        return [("ingress", ["put"], [_ros2_topic(d, topic) for topic in hint_topics]),
                ("ingress", ["declare_subscriber"], reads),
                ("egress", ["put", "delete"], reads),
                ("ingress", ["query"], machinery),  # transient-local history (a map, /tf_static)...
                ("egress", ["reply"], reads),  # ...whose replies carry the topic's own key
                ("ingress", ["liveliness_token"], tokens + [f"{d}/**/@adv/sub/**"]),
                ("ingress", ["declare_liveliness_subscriber", "liveliness_query"], graph + machinery),
                ("egress", ["liveliness_token"], graph + machinery)]
    return []


def _grants(fleet: str, who: Identity) -> list[tuple[str, list[str], list[str]]]:
    """(flow, messages, key expressions) this identity is allowed, as seen by the router,
    less the declarations that :func:`_declarations` adds.

    ``ingress``: what the router accepts from this client; ``egress``: what the router
    passes on to it. Zenoh applies a rule to a message only when the rule's key
    expression includes the message's key, so a wildcard request (``localize/*``)
    from a robot matches none of its grants and is denied.
    """
    f, i = fleet, who.id
    if who.role == "robot":
        requests = [net.localize_key(f, i), net.scheduler_localize_key(f, "*", i)]
        streams = [f"vgm/{f}/robot/{i}/*"]
        schedulers = [net.scheduler_alive_key(f)]
        return [("ingress", ["query"], requests),
                ("egress", ["reply"], requests),
                ("ingress", ["declare_liveliness_subscriber", "liveliness_query"], schedulers),
                ("egress", ["liveliness_token"], schedulers),
                ("ingress", ["put", "delete", "declare_subscriber"], streams),
                ("egress", ["put", "delete"], streams)]
    if who.role == "scheduler":
        served = [net.localize_key(f), net.scheduler_localize_key(f, i)]
        workers = [net.worker_key(f, "*", "match"), net.worker_key(f, "*", "info")]
        return [("ingress", ["declare_queryable", "reply"], served),
                ("egress", ["query"], served),
                ("ingress", ["query"], workers),
                ("egress", ["reply"], workers),
                ("ingress", ["liveliness_token"], [net.scheduler_alive_key(f, i)]),
                ("ingress", ["declare_liveliness_subscriber", "liveliness_query"], [net.alive_key(f)]),
                ("egress", ["liveliness_token"], [net.alive_key(f)]),
                ("ingress", ["declare_subscriber"], [net.worker_key(f, "*", "stats")]),
                ("egress", ["put"], [net.worker_key(f, "*", "stats")]),
                ("ingress", ["put"], [net.scheduler_stats_key(f, i)])]
    if who.role == "worker":
        served = [net.worker_key(f, i, "match"), net.worker_key(f, i, "info")]
        return [("ingress", ["declare_queryable", "reply"], served),
                ("egress", ["query"], served),
                ("ingress", ["liveliness_token"], [net.alive_key(f, i)]),
                ("ingress", ["put"], [net.worker_key(f, i, "stats")])]
    if who.role == "simulator":  # the simulated world: every robot's sensors out, every command in
        commands = [net.robot_key(f, "*", "cmd_vel")]
        return [("ingress", ["put"], [net.robot_key(f, "*", what) for what in ("camera", "odom", "truth")]),
                ("ingress", ["declare_subscriber"], commands),
                ("egress", ["put"], commands)]
    if who.role == "operator":  # ROS 2 only: _ros2_grants
        return []
    # monitor: read only
    watched = [net.scheduler_stats_key(f), net.worker_key(f, "*", "stats"), net.robot_key(f, "*", "pose"),
               net.robot_key(f, "*", "truth")]
    alive = [f"vgm/{f}/alive/**"]
    return [("ingress", ["declare_subscriber"], watched),
            ("egress", ["put"], watched),
            ("ingress", ["declare_liveliness_subscriber", "liveliness_query"], alive),
            ("egress", ["liveliness_token"], alive)]


def _declarations(grants: dict[Identity, list]) -> dict[Identity, list]:
    """Adds the egress declarations each identity needs: a publisher learns of the subscribers
    (a querier of the queryables) that match it through declarations the router sends it,
    and those carry the subscriber's own, often wildcard, key (``vgm/<fleet>/robot/*/pose``),
    which a grant on the publisher's key (``.../robot/r0/*``) does not include. So each gets
    exactly the subscriber (queryable) keys, allowed to anyone, that intersect its own
    publications (queries); without them a declared publisher sends nothing.
    """
    import zenoh

    def keys(grant_list, flow, message):
        return [k for fl, messages, ks in grant_list if fl == flow and message in messages for k in ks]

    out = {}
    for identity, own in grants.items():
        extra = []
        for declared, used in (("declare_subscriber", "put"), ("declare_queryable", "query")):
            mine = [zenoh.KeyExpr(k) for k in keys(own, "ingress", used)]
            theirs = dict.fromkeys(k for g in grants.values() for k in keys(g, "ingress", declared))
            matching = [k for k in theirs if any(zenoh.KeyExpr(k).intersects(m) for m in mine)]
            if matching:
                extra.append(("egress", [declared], matching))
        out[identity] = own + extra
    return out


MESH_SUBJECT = "router"  # the routers' certificate's common name: in a mesh each connects to the others


def access_control(fleet: str, who: list[Identity], *, auth: str = "cert", ros2_domain: int = 0,
                   ros2_namespaces=None, mesh: bool = False) -> dict:
    """The router's ``access_control`` section: deny by default, each identity its grants, the
    ROS 2 ones on ``ros2_domain`` with each robot's namespace (:func:`ros2_space`). With ``mesh``,
    the other routers (their certificate, :data:`MESH_SUBJECT`) carry everything: each router
    holds every identity to its grants where it joins, so what crosses between routers was
    already allowed at its edge."""
    if auth not in ("cert", "password"):
        raise ValueError(f"auth is 'cert' or 'password', got {auth!r}")
    by = "cert_common_names" if auth == "cert" else "usernames"
    space = ros2_space([i.id for i in who if i.role == "robot"], domain=ros2_domain, namespaces=ros2_namespaces)
    rules, subjects, policies = [], [], []
    grants = _declarations({identity: _grants(fleet, identity) + _ros2_grants(identity, space) for identity in who})
    for identity in who:
        ids = []
        for n, (flow, messages, keys) in enumerate(grants[identity]):
            ids.append(f"{identity.name} {flow} {n}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow], "messages": messages,
                          "key_exprs": keys})
        subjects.append({"id": identity.name, by: [identity.name]})
        policies.append({"id": identity.name, "rules": ids, "subjects": [identity.name]})
    if mesh:
        rules += [{"id": f"mesh {flow}", "permission": "allow", "flows": [flow],
                   "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                   "key_exprs": ["**"]} for flow in ("ingress", "egress")]
        subjects.append({"id": "mesh", "cert_common_names": [MESH_SUBJECT]})
        policies.append({"id": "mesh", "rules": ["mesh ingress", "mesh egress"], "subjects": ["mesh"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _tls(certs: Path, **files: str) -> dict:
    # Paths as given: a relative one is relative to the directory the process runs in.
    return {"root_ca_certificate": str(certs / "ca.pem"), **{k: str(certs / v) for k, v in files.items()},
            "enable_mtls": True}


def router_config(fleet: str, who: list[Identity], certs: str | Path, *, listen=("tls/0.0.0.0:7447",),
                  auth: str = "cert", dictionary_file: str | Path | None = None, ros2_domain: int = 0,
                  ros2_namespaces=None, connect=()) -> dict:
    """The router's Zenoh configuration: TLS only, client certificates (or passwords) required, the ACL
    (:func:`access_control`). ``connect``: the other routers of a mesh, reached with the routers'
    certificate (which they accept as :data:`MESH_SUBJECT`); certificates only."""
    certs = Path(certs)
    if connect and auth != "cert":
        raise ValueError("routers of a mesh know each other by their certificate: a mesh needs auth='cert'")
    tls = _tls(certs, listen_private_key="router-key.pem", listen_certificate="router.pem")
    config = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
        "access_control": access_control(fleet, who, auth=auth, ros2_domain=ros2_domain,
                                         ros2_namespaces=ros2_namespaces, mesh=bool(connect)),
    }
    if connect:  # keep trying a router that is down: it may be restarting
        config["connect"] = {"endpoints": list(connect), "timeout_ms": -1, "exit_on_failure": False}
        tls.update(connect_private_key=str(certs / "router-key.pem"), connect_certificate=str(certs / "router.pem"))
    if auth == "password":
        config["transport"]["link"]["tls"]["enable_mtls"] = False
        config["transport"]["auth"] = {"usrpwd": {"dictionary_file": str(dictionary_file)}}
    return config


def client_config(identity: Identity, certs: str | Path, *, connect=("tls/localhost:7447",), auth: str = "cert",
                  password: str | None = None) -> dict:
    """One process's Zenoh configuration: a client of the router over TLS, with its certificate
    (or, with ``auth="password"``, its user name and password)."""
    certs = Path(certs)
    if auth == "cert":
        tls = _tls(certs, connect_private_key=f"{identity.name}-key.pem", connect_certificate=f"{identity.name}.pem")
    else:
        tls = {"root_ca_certificate": str(certs / "ca.pem")}
    config = {
        "mode": "client",
        # Wait for the router instead of failing when it is not up yet (start order does not matter).
        "connect": {"endpoints": list(connect), "timeout_ms": -1, "exit_on_failure": False},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
    }
    if identity.role in ("robot", "operator"):
        # The file a ROS 2 process joins with: rmw_zenoh's best-effort TRANSIENT_LOCAL publishers (an
        # advanced publisher with a cache, ordered by timestamp) cannot be made in a client without them.
        config["timestamping"] = {"enabled": True}
    if auth == "password":
        config["transport"]["auth"] = {"usrpwd": {"user": identity.name, "password": password}}
    return config


def write_dev_certs(certs: str | Path, who: list[Identity], *, hosts=("localhost", "127.0.0.1"),
                    days: int = 365) -> Path:
    """A development CA (``ca.pem``, ``ca-key.pem``), the router's certificate for ``hosts``
    (its SAN: the names clients connect to) and one client certificate per identity (common
    name ``<role>-<id>``); EC P-256 keys, mode 0600, valid ``days``.

    Run again with more identities: the CA and the certificates already there are kept
    (the router's is made anew, for ``hosts``). Delete the folder to start over.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as error:  # pragma: no cover - the extra is missing
        raise RuntimeError("dev certificates need the cryptography package: "
                           "pip install 'panorama-vgm-fleet[secure]'") from error

    certs = Path(certs)
    certs.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(minutes=5)
    pem = serialization.Encoding.PEM

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "vgm fleet"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write(stem, key, cert):
        key_path = certs / f"{stem}-key.pem"
        key_path.touch(mode=0o600)
        key_path.chmod(0o600)
        key_path.write_bytes(key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        (certs / f"{stem}.pem").write_bytes(cert.public_bytes(pem))

    def builder(subject, issuer, public_key):
        return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
                .serial_number(x509.random_serial_number()).not_valid_before(now)
                .not_valid_after(now + datetime.timedelta(days=days)))

    if (certs / "ca.pem").is_file() and (certs / "ca-key.pem").is_file():  # more identities for the same CA
        ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
        ca_key = serialization.load_pem_private_key((certs / "ca-key.pem").read_bytes(), password=None)
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        usage = dict.fromkeys(("content_commitment", "key_encipherment", "data_encipherment", "key_agreement",
                               "encipher_only", "decipher_only"), False)
        ca = (builder(name("vgm fleet dev CA"), name("vgm fleet dev CA"), ca_key.public_key())
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, **usage),
                             critical=True)
              .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
              .sign(ca_key, hashes.SHA256()))
        write("ca", ca_key, ca)
        for old in certs.glob("*.pem"):  # signed by a CA that is gone
            if old.name not in ("ca.pem", "ca-key.pem"):
                old.unlink()

    def leaf(stem, usage, san=(), *, anew=False):
        if not anew and (certs / f"{stem}.pem").is_file() and (certs / f"{stem}-key.pem").is_file():
            return
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (builder(name(stem), ca.subject, key.public_key())
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False))
        if san:  # what clients check the router's name against (verify_name_on_connect)
            cert = cert.add_extension(x509.SubjectAlternativeName(list(san)), critical=False)
        write(stem, key, cert.sign(ca_key, hashes.SHA256()))

    def host(h):
        try:
            return x509.IPAddress(ipaddress.ip_address(h))
        except ValueError:
            return x509.DNSName(h)

    # A router serves its clients and, in a mesh, is the client of the other routers.
    leaf("router", [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH], [host(h) for h in hosts],
         anew=True)
    for identity in who:
        leaf(identity.name, [ExtendedKeyUsageOID.CLIENT_AUTH])
    return certs


def _json5(path: Path, comment: str, config: dict) -> None:
    lines = "".join(f"// {line}\n" for line in comment.splitlines())
    path.write_text(lines + json.dumps(config, indent=2) + "\n")


def _usage(identity: Identity, fleet: str, path: Path, connect: str, space: Ros2Space) -> str:
    common = f"--fleet {fleet} --zenoh {path} --connect {connect}"
    ros2 = f"ZENOH_SESSION_CONFIG_URI={path} RMW_IMPLEMENTATION=rmw_zenoh_cpp ROS_DOMAIN_ID={space.domain}"
    return {"robot": f"vgm agent --source zenoh --robot-id {identity.id} --map MAP {common}\n"
                     f"  or LocalizationClient({identity.id!r}, fleet={fleet!r}, zenoh_config={str(path)!r}, "
                     f"connect=({connect!r},))\n"
                     f"  or its ROS 2 processes (namespace {space.namespaces.get(identity.id)}): {ros2} ros2 launch",
            "scheduler": f"vgm scheduler --id {identity.id} {common}",
            "worker": f"vgm worker --id {identity.id} --map MAP {common}",
            "simulator": f"vgm sim --map MAP {common}",
            "monitor": f"vgm status {common}",
            "operator": f"{ros2} rviz2"}[identity.role]


def write_secure_configs(out: str | Path, *, fleet: str = net.DEFAULT_FLEET, robots=(), schedulers=(), workers=(),
                         simulators=(), monitors=(), operators=(), listen=("tls/0.0.0.0:7447",),
                         connect=("tls/localhost:7447",), hosts=("localhost", "127.0.0.1"), auth: str = "cert",
                         dev_certs: bool = False, certs: str | Path | None = None, ros2_domain: int = 0,
                         ros2_namespaces=None, mesh=()) -> dict[str, Path]:
    """Writes ``OUT/router.json5`` and ``OUT/clients/<role>-<id>.json5`` for every identity
    (and, with ``dev_certs``, the certificates in ``certs``, default ``OUT/certs/``); returns
    the written files by name (``router``, and each identity's ``<role>-<id>``).

    ``mesh``: the endpoints of more routers, each as the first: ``OUT/router-<n>.json5`` (``router-1``
    ...) listens on the n-th and connects to every other router; ``router.json5`` connects to them
    all. Every router holds the same access control; list them all in ``connect`` for the clients.

    ``ros2_domain`` is the robots' ``ROS_DOMAIN_ID``; ``ros2_namespaces`` (robot id -> namespace)
    overrides a robot's default ROS 2 namespace (:func:`ros2_space`, checked before anything is written).

    Paths are written as given: relative ones are relative to the directory the fleet's
    processes run in. With ``auth="password"``, each client file holds a fresh random
    password and the router's dictionary (``OUT/passwords.txt``, mode 0600) holds them all.
    """
    out = Path(out)
    who = identities(robots=robots, schedulers=schedulers, workers=workers, simulators=simulators, monitors=monitors,
                     operators=operators)
    if not who:
        raise ValueError("no identities: name at least one robot, scheduler, worker, simulator, monitor or operator")
    space = ros2_space(list(robots), domain=ros2_domain, namespaces=ros2_namespaces)
    if auth not in ("cert", "password"):
        raise ValueError(f"auth is 'cert' or 'password', got {auth!r}")
    certs = Path(certs) if certs is not None else out / "certs"
    if dev_certs:
        write_dev_certs(certs, who if auth == "cert" else [], hosts=hosts)
    needed = ["ca.pem", "router.pem", "router-key.pem"]
    if auth == "cert":
        needed += [f for i in who for f in (f"{i.name}.pem", f"{i.name}-key.pem")]
    missing = [f for f in needed if not (certs / f).is_file()]
    if missing:
        raise FileNotFoundError(f"missing in {certs}: {', '.join(missing)} (dev_certs=True, or --dev-certs, "
                                "makes a development CA and certificates)")
    (out / "clients").mkdir(parents=True, exist_ok=True)
    passwords = {i.name: secrets.token_urlsafe(24) for i in who} if auth == "password" else {}
    dictionary = None
    if passwords:
        dictionary = out / "passwords.txt"
        dictionary.touch(mode=0o600)
        dictionary.chmod(0o600)
        dictionary.write_text("".join(f"{user}:{pw}\n" for user, pw in passwords.items()))
    written = {"router": out / "router.json5"}
    routers = [(written["router"], list(listen))] + [(out / f"router-{n}.json5", [e]) for n, e in enumerate(mesh, 1)]
    for path, listens in routers:
        others = [e for other, endpoints in routers if other != path for e in endpoints[:1]]
        written[path.stem] = path
        _json5(path, f"vgm fleet '{fleet}': {'a router of a mesh' if mesh else 'the router'}. TLS only, "
               f"{'client certificates' if auth == 'cert' else 'user names and passwords'} required, deny by "
               f"default.\nWritten by `vgm secure-config`.\n  vgm router --zenoh {path}",
               router_config(fleet, who, certs, listen=listens, auth=auth, dictionary_file=dictionary,
                             ros2_domain=ros2_domain, ros2_namespaces=ros2_namespaces, connect=others))
    for identity in who:
        path = written[identity.name] = out / "clients" / f"{identity.name}.json5"
        if passwords:
            path.touch(mode=0o600)
            path.chmod(0o600)
        _json5(path, f"vgm fleet '{fleet}': {identity.role} {identity.id}, a client of the router"
               f" ({'holds its password' if passwords else 'names its key'}: keep it private).\n"
               f"Written by `vgm secure-config`.\n  {_usage(identity, fleet, path, connect[0], space)}",
               client_config(identity, certs, connect=connect, auth=auth, password=passwords.get(identity.name)))
    return written
