"""Access control of a multi-process cell: who may put on which key.

The supervisor's zenoh router enforces it on every message that enters it (zenoh's
`access_control`, subjects identified by the common name of their TLS certificate, see
vfd_hal/keys.py). Default deny. Every authenticated identity may subscribe to the cell's
streams, hold its own liveliness token and ask the supervisor for the time; it may put only
on the keys of its role:

| identity     | may put on (under `vfd/<cell>/`)                                   |
|--------------|--------------------------------------------------------------------|
| `ft`         | `ft/**`                                                           |
| `camera`     | `camera/**`                                                       |
| `laser`      | `laser/state`, `laser/events`                                     |
| `arm`        | `arm/state`, `arm/pose`, `arm/events`                             |
| `detector`   | `detector/**`                                                     |
| `controller` | `arm/cmd/twist`, `controller/**`                                  |
| `plant`      | `plant/**`                                                        |
| `sim`        | what `ft`, `camera`, `laser` and `arm` may (one simulated world)   |
| `supervisor` | `supervisor/**`, `clock/tick/*`, the e-stop key, `laser/cmd`      |
| `operator`   | the e-stop key, `operator/**`                                     |

and every node process `clock/ack/<its node>` (lockstep splits), `<its node>/events` and
`<its node>/report` (its final report, for a supervisor on another host) and
`<its node>/heartbeat` (10 Hz: the supervisor's proof that the process and its link live).
Messages the router itself publishes (its local session) are not subject to these rules.
zenoh-python 1.x `access_control` schema: rules (id, messages, flows, permission,
key_exprs), subjects (id, cert_common_names), policies (rules, subjects)
(https://zenoh.io/docs/manual/access-control/).
"""

from __future__ import annotations

NODE_NAMES = ("ft", "camera", "laser", "arm", "detector", "controller")
DEVICE_NODES = ("ft", "camera", "laser", "arm")
SIM_GROUP = "sim"  # the identity of a process hosting the devices of one simulated world

READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query",
                 "query"]
EGRESS_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                   "reply", "liveliness_token", "declare_liveliness_subscriber",
                   "liveliness_query"]


def put_rights(cell: str, estop_key: str) -> dict[str, list[str]]:
    """Key expressions each identity may put on."""
    c = f"vfd/{cell}"
    rights = {
        "ft": [f"{c}/ft/**"],
        "camera": [f"{c}/camera/**"],
        "laser": [f"{c}/laser/state", f"{c}/laser/events"],
        "arm": [f"{c}/arm/state", f"{c}/arm/pose", f"{c}/arm/events"],
        "detector": [f"{c}/detector/**"],
        "controller": [f"{c}/arm/cmd/twist", f"{c}/controller/**"],
        "plant": [f"{c}/plant/**"],
        "supervisor": [f"{c}/supervisor/**", f"{c}/clock/tick/*", f"{c}/{estop_key}",
                       f"{c}/laser/cmd"],
        "operator": [f"{c}/{estop_key}", f"{c}/operator/**"],
    }
    rights[SIM_GROUP] = [k for n in DEVICE_NODES for k in rights[n]]
    return rights


def members(ident: str) -> tuple[str, ...]:
    """The nodes an identity speaks for."""
    if ident == SIM_GROUP:
        return DEVICE_NODES
    return (ident,) if ident in NODE_NAMES else ()


def access_control(cell: str, estop_key: str) -> dict:
    """The router's zenoh `access_control` section for this cell."""
    c = f"vfd/{cell}"
    rights = put_rights(cell, estop_key)
    rules = [
        {"id": "read", "messages": READ_MESSAGES, "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{c}/**"]},
        {"id": "egress", "messages": EGRESS_MESSAGES, "flows": ["egress"],
         "permission": "allow", "key_exprs": [f"{c}/**"]},
    ]
    subjects, policies = [], []
    for ident, keys in rights.items():
        own = list(keys)
        for n in members(ident):
            own += [f"{c}/clock/ack/{n}", f"{c}/{n}/events", f"{c}/{n}/report",
                    f"{c}/{n}/heartbeat"]
        rules.append({"id": f"put_{ident}", "messages": ["put", "delete"],
                      "flows": ["ingress"], "permission": "allow",
                      "key_exprs": sorted(set(own))})
        rules.append({"id": f"alive_{ident}", "messages": ["liveliness_token"],
                      "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"{c}/alive/{n}" for n in (
                          NODE_NAMES if ident == "supervisor" else members(ident) or (ident,))]})
        subjects.append({"id": f"subject_{ident}", "cert_common_names": [ident]})
        policies.append({"rules": ["read", "egress", f"put_{ident}", f"alive_{ident}"],
                         "subjects": [f"subject_{ident}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
