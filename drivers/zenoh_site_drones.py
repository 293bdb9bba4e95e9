"""A hardened site with several drones: one identity per drone daemon, the site router as hub.

``asfm site init DIR --drone A --drone B ...`` makes, beside the CA and the operators', viewers'
and mocap bridges' identities, one identity per drone daemon (``daemon-<drone>``: certificate,
key, password, Zenoh config) and a router (``router``) that every session of the site connects
to, daemons included. One ``--drone`` is the one-daemon site of :mod:`asfm.drivers.zenoh_site`,
unchanged.

Topology, and why it is a hub
-----------------------------
Zenoh's access control is an interceptor on the links of the session that holds it: a rule
judges a message by the identity (certificate common name, user name) of the link it arrives on
(ingress) or leaves by (egress), never by who first sent it. What a session forwards for another
arrives with the forwarder's identity. Two facts of eclipse-zenoh 1.10 (checked here, NOTES.md
"Zenoh"; and the Zenoh team's advice in eclipse-zenoh/zenoh#2137: ACL-enforcing instance in
router mode, the others clients, scouting off, static endpoints, "if your intention was to have
a P2P deployment ... each peer enforces its own ACL"):

- peers do not forward between two other peers; a peer does route for its clients;
- a session in ``mode: "router"`` routes between every client connected to it.

A mesh of daemons (each listening, each connecting to the others, members as clients of one
daemon) fails the issue's rule: an operator's command to drone B, or the mocap a bridge sends to
daemon A, reaches daemon B over A's link, as ``daemon-A``; B's rules would have to let ``daemon-A``
query B's control and publish mocap, which is exactly what A's identity must not do. Making every
member a peer linked to every daemon keeps the identities, but then nothing crosses between two
members (a viewer would not see the mocap bridge's frames) and every member's config lists every
daemon.

So every session has one link, to the router, and the router holds the site's rules: each
message is judged on the link of the identity that sent it, and what each session receives is
judged on its own link. ``daemon-A`` may put only ``asfm/<site>/A/{telemetry,vehicle,events}``,
declare the token ``asfm/<site>/A/daemon``, serve and answer ``asfm/<site>/A/{status,control/**}``
and subscribe to the mocap and every drone's telemetry; a put of ``asfm/<site>/B/telemetry`` or a
query of ``asfm/<site>/B/control/...`` from it is dropped at the router, on A's link
(``default_permission: deny``). Queries reach daemon A only on ``A/status`` and ``A/control/**``
(egress rules), and the operator's name still travels in the key (``control/<operator>``: the
router lets each operator query its own key of each drone only). The daemons are clients: they
listen nowhere, so no session can reach one but through the router. The cost: the router is
part of the site (``asfm site router --zenoh-config DIR/router.json5``, beside the daemons), and
while it is down no daemon has mocap, which their supervisors treat like any lost feed.

Every link is mutual TLS with a certificate of the site CA and a user/password; a subject is the
pair (common name, user), so both factors must agree. The router only listens: its certificate
names the hosts it is reached by, and it needs no password of its own.

Within the rules, a daemon also checks a neighbour's telemetry: the ``source`` field it carries
must be the drone its key names (``asfm.daemon.tracker``), else it is not used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from asfm.schemas import Keys

from .zenoh_site import (
    CONNECT_TIMEOUT_MS,
    FLOWS_IN,
    FLOWS_OUT,
    TEMPLATE_PASSWORD,
    Member,
    SiteFolderRefused,
    _json5,
    _open_site_folder,
    _rule,
    _subject,
    _writer,
    endpoint_host,
)

ROUTER = "router"
_NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def daemon_name(drone: str) -> str:
    """The member name (certificate common name, user, file stem) of drone ``drone``'s daemon."""
    return f"daemon-{drone}"


@dataclass
class DronesPlan:
    """Everything the configs of a several-drone site are built from.

    ``endpoint`` is where every session reaches the router (its certificate names that host),
    ``listen`` what the router listens on (default: the same). ``install_dir`` is the folder as
    the configs refer to it (e.g. ``/etc/asfm/site``)."""

    site: str
    drones: tuple[str, ...]
    endpoint: str
    members: list[Member] = field(default_factory=list)
    listen: str = ""
    install_dir: str = ""
    passwords: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.drones) < 2:
            raise ValueError("a several-drone site needs at least two drones (one: asfm.drivers.zenoh_site)")
        if len(set(self.drones)) != len(self.drones):
            twice = sorted({d for d in self.drones if self.drones.count(d) > 1})
            raise ValueError(f"drone {twice[0]!r} is given twice: one daemon per drone")
        for ep in (self.endpoint, self.listen):
            if ep and not ep.startswith("tls/"):
                raise ValueError(f"endpoint {ep!r}: a hardened site uses TLS endpoints (tls/HOST:PORT)")
        names = [m.name for m in self.members]
        if len(set(names)) != len(names):
            twice = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"member names must be unique: {twice[0]!r} is given twice "
                             f"(daemons are named {daemon_name('<drone>')}, the hub {ROUTER!r})")
        for d in self.drones:
            Keys(self.site, d)  # each a key chunk
        for m in self.members:
            Keys(self.site).control_for(m.name)  # each name one key chunk (it becomes one)

    def keys(self, drone: str) -> Keys:
        return Keys(self.site, drone)

    @property
    def site_keys(self) -> Keys:
        return Keys(self.site, self.drones[0])

    def path(self, name: str) -> str:
        return f"{self.install_dir.rstrip('/')}/{name}"

    def by_role(self, role: str) -> list[Member]:
        return [m for m in self.members if m.role == role]

    def drone_of(self, m: Member) -> str:
        """The drone a daemon member flies."""
        return m.name.removeprefix("daemon-")


# ------------------------------------------------------------------ access control (held by the router)


def _every_drone(k: Keys, leaf: str) -> str:
    return f"asfm/{k.site}/*/{leaf}"


def member_rules(plan: DronesPlan, m: Member) -> list[dict]:
    """The allow rules of one member, as the router enforces them on that member's link."""
    k, n = plan.site_keys, m.name
    streams = [_every_drone(k, leaf) for leaf in ("telemetry", "vehicle", "events")]
    if m.role == "daemon":
        mine = plan.keys(plan.drone_of(m))
        served = [mine.status, mine.control_all]
        return [
            _rule(f"{n}: publish", ["put"], FLOWS_IN, [mine.telemetry, mine.vehicle, mine.events]),
            _rule(f"{n}: subscribers", ["declare_subscriber"], FLOWS_OUT, streams),
            _rule(f"{n}: subscribe", ["declare_subscriber"], FLOWS_IN, [k.mocap, k.all_drones_telemetry]),
            _rule(f"{n}: receive", ["put"], FLOWS_OUT, [k.mocap, k.all_drones_telemetry]),
            _rule(f"{n}: serve", ["declare_queryable"], FLOWS_IN, served),
            _rule(f"{n}: queries", ["query"], FLOWS_OUT, served),
            _rule(f"{n}: answer", ["reply"], FLOWS_IN, served),
            # its token, and the look-up for another daemon already flying this drone
            _rule(f"{n}: token", ["liveliness_token", "liveliness_query"], FLOWS_IN, [mine.daemon]),
            _rule(f"{n}: tokens", ["liveliness_token", "reply"], FLOWS_OUT, [mine.daemon]),
        ]
    if m.role in ("viewer", "operator"):
        topics = [*streams, k.mocap, k.sim_truth]
        status = [plan.keys(d).status for d in plan.drones]
        daemons = _every_drone(k, "daemon")
        rules = [
            _rule(f"{n}: subscribe", ["declare_subscriber"], FLOWS_IN, topics),
            _rule(f"{n}: receive", ["put"], FLOWS_OUT, topics),
            _rule(f"{n}: ask", ["query"], FLOWS_IN, status),
            _rule(f"{n}: answers", ["reply"], FLOWS_OUT, status),
            _rule(f"{n}: queryables", ["declare_queryable"], FLOWS_OUT, status),
            # which daemons are live (their tokens), as asked or as they come and go
            _rule(f"{n}: daemons", ["liveliness_query", "declare_liveliness_subscriber"], FLOWS_IN,
                  [daemons]),
            _rule(f"{n}: live daemons", ["liveliness_token", "reply"], FLOWS_OUT, [daemons]),
        ]
        if m.role == "operator":  # its own control key of every drone, no other
            mine = [plan.keys(d).control_for(n) for d in plan.drones]
            rules[2]["key_exprs"] = sorted([*status, *mine])
            rules[3]["key_exprs"] = sorted([*status, *mine])
            rules[4]["key_exprs"] = sorted([*status, *(plan.keys(d).control_all for d in plan.drones)])
        return rules
    if m.role == "mocap":
        tel = [plan.keys(d).telemetry for d in plan.drones]
        return [
            _rule(f"{n}: publish", ["put"], FLOWS_IN, [k.mocap_for(n), k.sim_truth]),
            _rule(f"{n}: subscribers", ["declare_subscriber"], FLOWS_OUT, [k.mocap, k.sim_truth]),
            _rule(f"{n}: subscribe", ["declare_subscriber"], FLOWS_IN, tel),
            _rule(f"{n}: receive", ["put"], FLOWS_OUT, tel),
        ]
    return []


def router_acl(plan: DronesPlan) -> dict:
    """The router's access control: one subject (certificate and user) and policy per member."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for m in plan.members:
        if m.role == "router":
            continue
        mr = member_rules(plan, m)
        rules += mr
        subjects.append(_subject(m))
        policies.append({"id": f"{m.name} ({m.role})", "rules": [r["id"] for r in mr], "subjects": [m.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ------------------------------------------------------------------ session configs


def _tls(plan: DronesPlan, name: str, *, listens: bool) -> dict:
    t = {
        "root_ca_certificate": plan.path("ca.crt"),
        "enable_mtls": True,  # both sides present a certificate; must be set on both sides
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    if listens:
        t["listen_certificate"] = plan.path(f"{name}.crt")
        t["listen_private_key"] = plan.path(f"{name}.key")
    else:
        t["connect_certificate"] = plan.path(f"{name}.crt")
        t["connect_private_key"] = plan.path(f"{name}.key")
    return t


def router_config(plan: DronesPlan) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": [plan.listen or plan.endpoint]},
        "connect": {"endpoints": []},
        "scouting": _NO_SCOUTING,
        "transport": {
            "link": {"protocols": ["tls"], "tls": _tls(plan, ROUTER, listens=True)},
            "auth": {"usrpwd": {"dictionary_file": plan.path("credentials.txt")}},
        },
        "access_control": router_acl(plan),
    }


def client_config(plan: DronesPlan, name: str) -> dict:
    """A member's session, a daemon's included: a client of the router, TLS only, listening nowhere."""
    return {
        "mode": "client",
        "connect": {"endpoints": [plan.endpoint], "timeout_ms": CONNECT_TIMEOUT_MS, "exit_on_failure": True},
        "listen": {"endpoints": []},
        "scouting": _NO_SCOUTING,
        "transport": {
            "link": {"protocols": ["tls"], "tls": _tls(plan, name, listens=False)},
            "auth": {"usrpwd": {"user": name, "password": plan.passwords[name]}},
        },
    }


def credentials(plan: DronesPlan) -> str:
    """The router's ``dictionary_file``: one ``user:password`` a line, every member but the router."""
    return "".join(f"{m.name}:{plan.passwords[m.name]}\n" for m in plan.members if m.name in plan.passwords)


# ------------------------------------------------------------------ writing a site folder


def write_drone_site(
    out_dir,
    site: str,
    drones: tuple[str, ...],
    *,
    endpoint: str,
    listen: str = "",
    operators: tuple[str, ...] = ("operator",),
    viewers: tuple[str, ...] = ("viewer",),
    mocaps: tuple[str, ...] = ("mocap",),
    hosts: tuple[str, ...] = (),
    install_dir: str = "",
    template: bool = False,
) -> DronesPlan:
    """Generate a several-drone site into ``out_dir`` (the folder rules, file modes and refusals of
    :func:`asfm.drivers.zenoh_site.write_site`): CA, a certificate and key per member (a daemon
    per drone, the router), the router's credentials, every member's Zenoh config. ``hosts``:
    the names and addresses the router is reached by (the host of ``endpoint`` always included).
    Returns the plan (with the passwords)."""
    from . import site_pki as pki

    out = Path(out_dir).absolute()
    if out.name == "..":
        out = Path(os.path.realpath(out))
    if not out.name:
        raise SiteFolderRefused(f"{out}: a site needs a folder of its own, not /")
    members = [Member(daemon_name(d), "daemon") for d in drones]
    members += [Member(n, "operator") for n in operators]
    members += [Member(n, "viewer") for n in viewers]
    members += [Member(n, "mocap") for n in mocaps]
    members.append(Member(ROUTER, "router"))
    plan = DronesPlan(site=site, drones=tuple(drones), endpoint=endpoint, members=members, listen=listen,
                      install_dir=install_dir or str(out))
    plan.passwords = {m.name: TEMPLATE_PASSWORD if template else pki.new_password()
                      for m in members if m.role != "router"}
    fd = _open_site_folder(out, template=template)
    try:
        write = _writer(out, fd, template=template)
        if not template:
            ca = pki.make_ca(f"asfm site {site} CA")
            write("ca.crt", ca.cert_pem(), False)
            write("ca.key", ca.key_pem(), True)
            for m in members:
                names = (*hosts, endpoint_host(endpoint)) if m.role == "router" else ()
                ident = pki.issue(ca, m.name, hosts=tuple(dict.fromkeys(h for h in names if h)))
                write(f"{m.name}.crt", ident.cert_pem(), False)
                write(f"{m.name}.key", ident.key_pem(), True)
            write("credentials.txt", credentials(plan), True)
        _write_configs(plan, write, private=not template)
        return plan
    finally:
        os.close(fd)


def _write_configs(plan: DronesPlan, write, *, private: bool) -> None:
    head = f"site {plan.site}, drones {', '.join(plan.drones)}; generated by asfm site init"
    if not private:
        head += f" --template: {TEMPLATE_PASSWORD} stands for the password a real site gets"
    write("router.json5", _json5(
        f"Zenoh router, the site's hub ({head}).\nasfm site router --zenoh-config THIS (or zenohd -c THIS). "
        "Holds the site's access control; every session connects to it.", router_config(plan)), private)
    for m in plan.members:
        if m.role == "router":
            continue
        if m.role == "daemon":
            what = (f"asfm daemon of drone {plan.drone_of(m)} ({head}), connecting to the router at "
                    f"{plan.endpoint}.\nasfm run --zenoh-config THIS (or [zenoh] config_file), with "
                    f"drone = \"{plan.drone_of(m)}\".")
        else:
            what = f"{m.role} {m.name} ({head}), connecting to the router at {plan.endpoint}."
        write(f"{m.name}.json5", _json5(what, client_config(plan, m.name)), private)
