"""The secure profile: mutual TLS and Zenoh's own access control on the run's router.

Every client proves who it is with a certificate signed by the run's CA (deploy/secure/make_certs.sh);
the router (the launcher) identifies it by the certificate's common name and applies this policy:

- nothing is allowed by default (an unknown name, even with a valid certificate, can do nothing);
- the known names (engine, scheduler, actuator, operator) may use the run's keys (``camless/**``);
- only the ``scheduler`` may query ``command/**`` (command valves);
- only the ``operator`` and the ``scheduler`` may query ``strategy/request`` (send strategies).

``router_config`` and ``client_config`` build the Zenoh configurations; ``write_client_config`` writes
one for a role to a file (``camless <role> --zenoh-config FILE``). deploy/secure/README.md explains
the profile and the files.
"""

from __future__ import annotations

import json
from pathlib import Path

from camless.runtime.bus import zenoh_config

KNOWN = ("engine", "scheduler", "actuator", "operator")
ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]


def access_control() -> dict:
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "the run", "permission": "allow", "flows": ["ingress", "egress"], "messages": ALL_MESSAGES,
             "key_exprs": ["camless/**"]},
            {"id": "valve commands", "permission": "deny", "flows": ["ingress"], "messages": ["query", "put"],
             "key_exprs": ["camless/*/command/**"]},
            {"id": "strategies", "permission": "deny", "flows": ["ingress"], "messages": ["query", "put"],
             "key_exprs": ["camless/*/strategy/request"]},
        ],
        "subjects": [
            {"id": name, "cert_common_names": [name]} for name in KNOWN
        ],
        "policies": [
            {"id": "known roles use the run", "rules": ["the run"], "subjects": list(KNOWN)},
            {"id": "only the scheduler commands valves", "rules": ["valve commands"], "subjects": ["engine", "actuator", "operator"]},
            {"id": "only operators send strategies", "rules": ["strategies"], "subjects": ["engine", "actuator"]},
        ],
    }


def _tls(cert_dir: Path, name: str, *, listen: bool) -> dict:
    d = Path(cert_dir).resolve()
    side = "listen" if listen else "connect"
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        f"{side}_certificate": str(d / f"{name}.pem"),
        f"{side}_private_key": str(d / f"{name}.key"),
        "enable_mtls": True,
        "verify_name_on_connect": False,  # loopback / IP endpoints: the CA and mutual TLS authenticate
    }


def check_cert_dir(cert_dir: Path, names=("router", *KNOWN)) -> None:
    missing = [f"{n}.{ext}" for n in ("ca",) for ext in ("pem",) if not (Path(cert_dir) / f"{n}.{ext}").exists()]
    missing += [f"{n}.{ext}" for n in names for ext in ("pem", "key") if not (Path(cert_dir) / f"{n}.{ext}").exists()]
    if missing:
        raise FileNotFoundError(f"{cert_dir} lacks {', '.join(missing)} (make them with deploy/secure/make_certs.sh {cert_dir})")


def router_config(cert_dir: Path, listen: str):
    c = zenoh_config(mode="router", listen=[listen])
    c.insert_json5("transport/link/tls", json.dumps(_tls(cert_dir, "router", listen=True)))
    c.insert_json5("access_control", json.dumps(access_control()))
    return c


def client_dict(cert_dir: Path, name: str, connect: str, lease_ms: int = 1000) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms}, "tls": _tls(cert_dir, name, listen=False)}},
    }


def client_config(cert_dir: Path, name: str, connect: str):
    import zenoh

    return zenoh.Config.from_json5(json.dumps(client_dict(cert_dir, name, connect)))


def write_client_config(path: Path, cert_dir: Path, name: str, connect: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(client_dict(cert_dir, name, connect), indent=1))
    return path


__all__ = ["access_control", "router_config", "client_config", "client_dict", "write_client_config", "check_cert_dir", "KNOWN"]
