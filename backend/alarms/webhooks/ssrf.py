"""The SSRF guard: which webhook URLs TubeWatch may send to, resolved once.

An admin-supplied URL must not turn the worker into a client of the internal network (cloud
metadata at 169.254.169.254, the database, the Redis broker on loopback, ...). So the URL is
parsed with the same parser the HTTP client uses (httpx), its host is resolved once, every
address it resolves to is checked, and the delivery then connects to a checked address: a DNS
answer that changes between check and connect (rebinding) cannot redirect the request.

TUBEWATCH_WEBHOOK_ALLOWED_HOSTS names hosts (or addresses) that may receive although they are
private or loopback, for control rooms on the plant network.
"""

from __future__ import annotations

import ipaddress
import re
import socket
import threading
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from ipaddress import IPv4Address, IPv4Network, IPv6Address, IPv6Network

import httpx

IPAddress = IPv4Address | IPv6Address
Resolver = Callable[[str, int], Sequence[str]]
"""``resolve(host, port)`` -> the host's addresses as strings, in connection preference order."""

DEFAULT_PORTS = {"http": 80, "https": 443}

# Special-purpose ranges (IANA IPv4/IPv6 Special-Purpose Address Registries, RFC 6890 and
# successors). Listed explicitly, with a name for the error message, because Python's
# ``is_global`` differs between patch releases and calls e.g. multicast and fec0::/10 global.
_REFUSED_V4: tuple[tuple[IPv4Network, str], ...] = tuple(
    (IPv4Network(net), label)
    for net, label in (
        ("0.0.0.0/8", "an unspecified ('this network') address"),
        ("10.0.0.0/8", "a private address"),
        ("100.64.0.0/10", "a shared (CGNAT) address"),
        ("127.0.0.0/8", "a loopback address"),
        ("169.254.0.0/16", "a link-local address"),
        ("172.16.0.0/12", "a private address"),
        ("192.0.0.0/24", "an IETF protocol assignment"),
        ("192.0.2.0/24", "a documentation address"),
        ("192.88.99.0/24", "a 6to4 relay anycast address"),
        ("192.168.0.0/16", "a private address"),
        ("198.18.0.0/15", "a benchmarking address"),
        ("198.51.100.0/24", "a documentation address"),
        ("203.0.113.0/24", "a documentation address"),
        ("224.0.0.0/4", "a multicast address"),
        ("240.0.0.0/4", "a reserved or broadcast address"),
    )
)
_REFUSED_V6: tuple[tuple[IPv6Network, str], ...] = tuple(
    (IPv6Network(net), label)
    for net, label in (
        ("::/128", "the unspecified address"),
        ("::1/128", "the loopback address"),
        ("::/96", "a deprecated IPv4-compatible address"),
        ("64:ff9b:1::/48", "a local-use NAT64 address"),
        ("100::/64", "a discard-only address"),
        ("2001::/23", "an IETF protocol assignment (Teredo and others)"),
        ("2001:db8::/32", "a documentation address"),
        ("3fff::/20", "a documentation address"),
        ("5f00::/16", "a segment-routing address"),
        ("fc00::/7", "a unique-local (private) address"),
        ("fe80::/10", "a link-local address"),
        ("fec0::/10", "a site-local address"),
        ("ff00::/8", "a multicast address"),
    )
)
_NAT64 = IPv6Network("64:ff9b::/96")
# DNS labels after IDNA encoding (letters, digits, hyphen; underscore as some zones use it).
_LABEL = r"[a-z0-9_](?:[a-z0-9_-]{0,61}[a-z0-9_])?"
_HOST_NAME = re.compile(rf"(?:{_LABEL}\.)*{_LABEL}\.?")


class UnsafeWebhookURL(ValueError):  # noqa: N818 (the name the issue gives it)
    """A webhook URL the guard refuses; the message gives the reason.

    retryable: True when the refusal may pass later on its own (the name did not resolve or
    resolution timed out); False when the URL or its addresses must be changed by an admin.
    """

    def __init__(self, reason: str, *, retryable: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.retryable = retryable


@dataclass(frozen=True)
class ResolvedTarget:
    """A URL that passed the guard, with the addresses to connect to.

    url: the URL as parsed (fragment dropped).
    scheme: "http" or "https".
    host: the host as sent in the Host header and TLS server name (IDNA ASCII, no brackets).
    port: TCP port (the scheme's default when the URL gives none).
    addresses: every address the host resolved to, in preference order; all were checked.
    allowed_by_setting: True when some address passed only because the allow-list names it.
    """

    url: str
    scheme: str
    host: str
    port: int
    addresses: tuple[IPAddress, ...]
    allowed_by_setting: bool

    @property
    def connect_address(self) -> IPAddress:
        """The checked address the delivery connects to."""
        return self.addresses[0]

    @property
    def host_is_address(self) -> bool:
        """True when the URL names an IP literal rather than a host name."""
        return _as_address(self.host) is not None


def _as_address(text: str) -> IPAddress | None:
    try:
        return ipaddress.ip_address(text.strip("[]"))
    except ValueError:
        return None


def address_refusal(address: IPAddress) -> str | None:
    """Why ``address`` may not receive webhooks (e.g. "a private address"), or None if it may.

    IPv6 forms that carry an IPv4 address (IPv4-mapped ::ffff:a.b.c.d, NAT64 64:ff9b::/96,
    6to4 2002::/16) are judged by the IPv4 address they reach.
    """
    if isinstance(address, IPv6Address):
        if address.ipv4_mapped is not None:
            inner, form = address.ipv4_mapped, "IPv4-mapped"
        elif address in _NAT64:
            inner, form = IPv4Address(int(address) & 0xFFFFFFFF), "NAT64"
        elif address.sixtofour is not None:
            inner, form = address.sixtofour, "6to4"
        else:
            inner = None
        if inner is not None:
            reason = address_refusal(inner)
            return None if reason is None else f"the {form} form of {inner}, {reason}"
        refused: Sequence[tuple[IPv4Network | IPv6Network, str]] = _REFUSED_V6
    else:
        refused = _REFUSED_V4
    for network, label in refused:
        if address in network:
            return f"{label} ({network})"
    if not address.is_global:
        return "not a globally routable address"
    return None


def _normalise_host(name: str) -> str:
    return name.strip().strip("[]").rstrip(".").lower()


def parse_allowed_hosts(raw: str | None) -> frozenset[str]:
    """TUBEWATCH_WEBHOOK_ALLOWED_HOSTS ("a.example, 10.0.0.5, ::1") as a normalised set."""
    return frozenset(_normalise_host(part) for part in (raw or "").split(",") if part.strip())


def system_resolver(host: str, port: int) -> list[str]:
    """The host's TCP addresses from the system resolver (getaddrinfo), duplicates dropped."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, proto=socket.IPPROTO_TCP)
    found: list[str] = []
    for _family, _type, _proto, _canon, sockaddr in infos:
        if str(sockaddr[0]) not in found:
            found.append(str(sockaddr[0]))
    return found


def _resolve_within(
    resolve: Resolver, host: str, port: int, timeout_s: float | None
) -> Sequence[str]:
    if timeout_s is None:
        return resolve(host, port)
    # getaddrinfo takes no timeout; a daemon thread lets the attempt give up on a hung
    # resolver (the lookup itself ends when the resolver's own timeouts run out).
    outcome: list[Sequence[str] | BaseException] = []

    def run() -> None:
        try:
            outcome.append(resolve(host, port))
        except BaseException as exc:  # handed to the caller's thread below
            outcome.append(exc)

    thread = threading.Thread(target=run, name=f"resolve {host}", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if not outcome:
        raise UnsafeWebhookURL(f"resolving {host} took longer than {timeout_s:g} s", retryable=True)
    if isinstance(outcome[0], BaseException):
        raise outcome[0]
    return outcome[0]


def check_url(
    url: str,
    allowed_hosts: Collection[str],
    *,
    resolve: Resolver = system_resolver,
    resolve_timeout_s: float | None = None,
) -> ResolvedTarget:
    """Parse, resolve and check a webhook URL; raises UnsafeWebhookURL with the reason.

    allowed_hosts: host names or addresses that may receive although private or loopback
        (TUBEWATCH_WEBHOOK_ALLOWED_HOSTS, see ``parse_allowed_hosts``).
    resolve: how host names become addresses; IP literals are never passed to it.
    resolve_timeout_s: give up resolving after this long (None: the resolver's own timeouts).

    A host is refused when any of its addresses is refused, not only the first: a name that
    points inside the network is a misconfiguration or an attack either way.
    """
    try:
        parsed = httpx.URL(url)
    except (httpx.InvalidURL, TypeError) as exc:
        raise UnsafeWebhookURL(f"not a valid URL: {exc}") from exc
    if parsed.scheme not in DEFAULT_PORTS:
        raise UnsafeWebhookURL(f"scheme {parsed.scheme!r} refused: only http and https")
    if parsed.userinfo:
        # Credentials in the URL would be logged with it; and "https://trusted@evil/" is a
        # classic way to make a URL look like another host.
        raise UnsafeWebhookURL("user name or password in the URL refused")
    host = parsed.raw_host.decode("ascii").lower().replace("%25", "%")
    if not host:
        raise UnsafeWebhookURL("the URL has no host")
    # Port 0 is falsy: "or" would turn an explicit :0 into the scheme's default port.
    port = DEFAULT_PORTS[parsed.scheme] if parsed.port is None else parsed.port
    if not 0 < port < 65536:
        raise UnsafeWebhookURL(f"port {port} refused")

    literal = _as_address(host)
    if literal is not None:
        addresses: list[IPAddress] = [literal]
    elif not _HOST_NAME.fullmatch(host) or len(host) > 253:
        # The parser percent-encodes what it does not understand ("exa mple" becomes
        # "exa%20mple"); such names are not sent to the resolver.
        raise UnsafeWebhookURL(f"host name {host!r} is not a valid DNS name")
    else:
        try:
            found = _resolve_within(resolve, host, port, resolve_timeout_s)
        except OSError as exc:
            raise UnsafeWebhookURL(f"host {host} does not resolve: {exc}", retryable=True) from exc
        addresses = []
        for text in found:
            address = _as_address(text)
            if address is None:
                raise UnsafeWebhookURL(f"host {host} resolved to {text!r}, not an address")
            if address not in addresses:
                addresses.append(address)
        if not addresses:
            raise UnsafeWebhookURL(f"host {host} resolved to no address", retryable=True)

    allowed = {_normalise_host(entry) for entry in allowed_hosts}
    allowed_addresses = {a for a in map(_as_address, allowed) if a is not None}
    host_allowed = _normalise_host(host) in allowed
    allowed_by_setting = False
    for address in addresses:
        reason = address_refusal(address)
        if reason is None:
            continue
        if host_allowed or address in allowed_addresses:
            allowed_by_setting = True
            continue
        raise UnsafeWebhookURL(
            f"address {address} of host {host} refused: {reason}; list the host in "
            "TUBEWATCH_WEBHOOK_ALLOWED_HOSTS to allow it"
        )
    return ResolvedTarget(
        url=str(parsed.copy_with(fragment=None)),
        scheme=parsed.scheme,
        host=host,
        port=port,
        addresses=tuple(addresses),
        allowed_by_setting=allowed_by_setting,
    )
