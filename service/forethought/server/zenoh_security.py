"""zenoh over TLS and its access control, from the service's settings.

Two sections of zenoh's own configuration, applied by
:func:`~forethought.server.zenoh_adapter.session_config` on top of ``zenoh_config_file``:

- ``transport/link/tls`` (:func:`tls_section`): the CA every peer's certificate must chain to, the
  service's certificate and key (for the links it accepts and the ones it opens) and, by
  default, mutual authentication: a peer without a certificate that CA signed cannot open a link.
- ``access_control`` (:func:`access_control_policy`): zenoh's ACL, deny by default. Subjects are
  certificate common names (so it needs mutual TLS): the service names may do anything under
  the prefix (serve, reply, declare liveliness tokens, the replicas' announcements); the client
  names may query under the prefix, follow the replicas' liveliness tokens and receive replies;
  nobody else, and nothing outside the prefix. A client-named peer that declares a queryable
  is never sent a query, and its replies and tokens are dropped.

Key expressions: ``<prefix>/**``, and since no wildcard matches a verbatim chunk (``@...``), each
replica-addressed prefix ``<prefix>/@<replica id>/**`` by name (the service's own: its
``replica_id``) and, for the service names only, the replicas' announcements
``<prefix>/@admin/**``. A client's query to a replica the policy does not name is refused (the
client then asks on the plain key).

The policy is generated rather than read from a file because it follows the key layout the service
defines (``<prefix>/...``, the replica-addressed keys, the liveliness tokens) and the message kinds a
peer-mode client needs (it routes its queries itself, so it must be told of the queryables);
an operator who wants another policy writes zenoh's ``access_control`` into ``zenoh_config_file``.

The ACL is enforced by the zenoh session it is configured in: the service's own, in peer mode,
where clients connect to it. Behind a router (``zenoh_mode = "client"``) the router enforces it:
give the router the same section (:func:`access_control_policy` with the prefix and every
replica's id, so fixed ``FORETHOUGHT_REPLICA_ID`` values).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from forethought.server.settings import ServiceSettings
from forethought_client.transports.zenoh import tls_config
from forethought_client.wire import replica_prefix

__all__ = ["MESSAGES", "access_control_policy", "access_control_section", "tls_section"]

#: Every message kind zenoh's ACL filters.
MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
# What a client's session sends (ingress at the service) and what it is sent (egress): queries and
# liveliness look-ups in; replies, the queryables' declarations (a peer routes its queries only
# to queryables it knows) and the replicas' liveliness tokens out.
_CLIENT_IN = ("query", "liveliness_query", "declare_liveliness_subscriber")
_CLIENT_OUT = ("reply", "declare_queryable", "liveliness_token")


def _allow(rule_id: str, flows: list[str], messages: Sequence[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": list(messages),
        "key_exprs": keys,
    }


def access_control_policy(
    prefix: str,
    service_names: Sequence[str],
    client_names: Sequence[str],
    replicas: Sequence[str] = (),
) -> dict[str, Any]:
    """zenoh's ``access_control`` section: deny by default; peers whose certificate's common name
    is in ``service_names`` may do anything under ``prefix``; those in ``client_names`` may query
    and follow liveliness there, on the plain keys and on the ``replicas``' addressed keys (see
    the module docstring)."""
    keys = [f"{prefix}/**", *(f"{replica_prefix(r, prefix)}/**" for r in replicas)]
    service_keys = [*keys, f"{prefix}/@admin/**"]
    rules = [
        _allow("service", ["ingress", "egress"], MESSAGES, service_keys),
        _allow("client-in", ["ingress"], _CLIENT_IN, keys),
        _allow("client-out", ["egress"], _CLIENT_OUT, keys),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    if service_names:
        subjects.append({"id": "services", "cert_common_names": list(service_names)})
        policies.append({"rules": ["service"], "subjects": ["services"]})
    if client_names:
        subjects.append({"id": "clients", "cert_common_names": list(client_names)})
        policies.append({"rules": ["client-in", "client-out"], "subjects": ["clients"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_section(settings: ServiceSettings) -> dict[str, Any] | None:
    """The settings' ``transport/link/tls`` section, or None without ``zenoh_tls_root_ca``."""
    if settings.zenoh_tls_root_ca is None:
        return None
    return tls_config(
        settings.zenoh_tls_root_ca,
        settings.zenoh_tls_cert,
        settings.zenoh_tls_key,
        mtls=settings.zenoh_tls_mtls and settings.zenoh_tls_cert is not None,
    )


def access_control_section(settings: ServiceSettings) -> dict[str, Any] | None:
    """The settings' ``access_control`` section, or None when ``zenoh_access_control`` is off."""
    if not settings.zenoh_access_control:
        return None
    return access_control_policy(
        settings.zenoh_prefix,
        settings.zenoh_acl_service_names,
        settings.zenoh_acl_client_names,
        [settings.replica_id],
    )
