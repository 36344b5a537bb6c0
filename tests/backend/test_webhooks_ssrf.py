"""The SSRF guard's decisions, on addresses and on URLs with resolution injected.

Nothing here connects anywhere, and no name reaches DNS: names are resolved by the test's own
resolver, and IP literals are never passed to a resolver.
"""

from __future__ import annotations

import ipaddress
import socket

import pytest

from backend.alarms.webhooks import (
    UnsafeWebhookURL,
    address_refusal,
    check_url,
    parse_allowed_hosts,
)


def resolver_to(*addresses: str):  # type: ignore[no-untyped-def]
    def resolve(host: str, port: int) -> list[str]:
        return list(addresses)

    return resolve


def no_resolver(host: str, port: int) -> list[str]:
    raise AssertionError(f"{host} should not have been resolved")


REFUSED = [
    ("10.1.2.3", "private"),
    ("172.16.5.4", "private"),
    ("172.31.255.255", "private"),
    ("192.168.1.1", "private"),
    ("127.0.0.1", "loopback"),
    ("127.9.8.7", "loopback"),
    ("0.0.0.0", "unspecified"),
    ("169.254.169.254", "link-local"),
    ("100.64.0.1", "CGNAT"),
    ("100.127.255.254", "CGNAT"),
    ("224.0.0.251", "multicast"),
    ("239.255.255.250", "multicast"),
    ("255.255.255.255", "broadcast"),
    ("240.0.0.1", "reserved"),
    ("192.0.2.10", "documentation"),
    ("198.18.0.1", "benchmarking"),
    ("192.0.0.8", "IETF"),
    ("::1", "loopback"),
    ("::", "unspecified"),
    ("fe80::1", "link-local"),
    ("fc00::1", "unique-local"),
    ("fd12:3456::1", "unique-local"),
    ("fec0::1", "site-local"),
    ("ff02::1", "multicast"),
    ("2001:db8::1", "documentation"),
    ("2001::1", "Teredo"),
    ("::ffff:127.0.0.1", "IPv4-mapped form of 127.0.0.1, a loopback"),
    ("::ffff:10.0.0.1", "IPv4-mapped form of 10.0.0.1, a private"),
    ("::ffff:169.254.169.254", "link-local"),
    ("64:ff9b::10.0.0.1", "NAT64 form of 10.0.0.1"),
    ("2002:7f00:1::1", "6to4 form of 127.0.0.1"),
    ("::127.0.0.1", "IPv4-compatible"),
]

ACCEPTED = [
    "8.8.8.8",
    "1.1.1.1",
    "100.128.0.1",  # just past the CGNAT range
    "172.32.0.1",  # just past 172.16/12
    "2606:4700:4700::1111",
    "2a00:1450:4001::200e",
    "::ffff:8.8.8.8",
    "64:ff9b::808:808",
    "2002:808:808::1",
]


@pytest.mark.parametrize(("address", "why"), REFUSED)
def test_internal_addresses_are_refused_with_the_reason(address: str, why: str) -> None:
    reason = address_refusal(ipaddress.ip_address(address))
    assert reason is not None and why in reason


@pytest.mark.parametrize("address", ACCEPTED)
def test_public_addresses_pass(address: str) -> None:
    assert address_refusal(ipaddress.ip_address(address)) is None


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("ftp://hooks.example/x", "scheme 'ftp'"),
        ("file:///etc/passwd", "scheme 'file'"),
        ("gopher://hooks.example/", "scheme 'gopher'"),
        ("javascript:alert(1)", "scheme"),
        ("hooks.example/x", "scheme"),
        ("https://admin:hunter2@hooks.example/x", "user name or password"),
        ("https://trusted.example@hooks.example/x", "user name or password"),
        ("http:///x", "no host"),
        ("http://exa mple.com/", "not a valid"),
        ("http://exa%00mple.com/", "not a valid"),
        ("http://a..b/", "not a valid"),
        ("http://[::1/", "not a valid URL"),
    ],
)
def test_bad_urls_are_refused_before_any_lookup(url: str, why: str) -> None:
    with pytest.raises(UnsafeWebhookURL, match=why) as refused:
        check_url(url, (), resolve=no_resolver)
    assert not refused.value.retryable


@pytest.mark.parametrize(
    "url",
    [
        "http://127.0.0.1/hook",
        "http://[::1]:8080/hook",
        "http://[::ffff:7f00:1]/hook",
        "https://10.0.0.5/hook",
        "http://169.254.169.254/latest/meta-data/",
        "http://[fe80::1%25eth0]/hook",
    ],
)
def test_address_literals_are_checked_without_a_lookup(url: str) -> None:
    with pytest.raises(UnsafeWebhookURL, match="refused") as refused:
        check_url(url, (), resolve=no_resolver)
    assert "TUBEWATCH_WEBHOOK_ALLOWED_HOSTS" in str(refused.value)


def test_a_name_resolving_inside_the_network_is_refused() -> None:
    with pytest.raises(UnsafeWebhookURL, match="address 10.0.0.7 of host hooks.example"):
        check_url("https://hooks.example/x", (), resolve=resolver_to("10.0.0.7"))


def test_one_internal_address_among_public_ones_is_enough_to_refuse() -> None:
    with pytest.raises(UnsafeWebhookURL, match="127.0.0.1"):
        check_url("https://hooks.example/x", (), resolve=resolver_to("8.8.8.8", "127.0.0.1"))


def test_a_public_name_resolves_to_a_target() -> None:
    target = check_url(
        "https://Hooks.Example:8443/alarms?k=1#frag",
        (),
        resolve=resolver_to("2606:4700:4700::1111", "8.8.8.8", "8.8.8.8"),
    )
    assert (target.scheme, target.host, target.port) == ("https", "hooks.example", 8443)
    assert target.addresses == (
        ipaddress.ip_address("2606:4700:4700::1111"),
        ipaddress.ip_address("8.8.8.8"),
    )
    assert target.connect_address == target.addresses[0]
    assert not target.allowed_by_setting and not target.host_is_address
    assert "#" not in target.url and target.url.endswith("/alarms?k=1")
    assert check_url("http://8.8.8.8/x", (), resolve=no_resolver).port == 80


def test_numeric_host_spellings_are_judged_by_what_they_resolve_to() -> None:
    # "2130706433" and "0x7f.1" are 127.0.0.1 to the C library; AI_NUMERICHOST keeps this
    # lookup local (it never asks DNS).
    def numeric(host: str, port: int) -> list[str]:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, 0, 0, socket.AI_NUMERICHOST)
        return [str(info[4][0]) for info in infos]

    for url in ("http://2130706433/x", "http://0x7f.1/x", "http://017700000001/x"):
        with pytest.raises(UnsafeWebhookURL, match="127.0.0.1"):
            check_url(url, (), resolve=numeric)


def test_the_allow_list_lets_named_hosts_and_addresses_receive() -> None:
    allowed = parse_allowed_hosts(" Control-Room.plant , 10.0.0.9,[::1], localhost.,")
    assert allowed == {"control-room.plant", "10.0.0.9", "::1", "localhost"}

    by_name = check_url(
        "https://control-room.plant/hook", allowed, resolve=resolver_to("10.0.0.8", "127.0.0.1")
    )
    assert by_name.allowed_by_setting
    assert check_url("http://localhost:9000/", allowed, resolve=resolver_to("127.0.0.1")).port == (
        9000
    )
    by_address = check_url("http://10.0.0.9/hook", allowed, resolve=no_resolver)
    assert by_address.allowed_by_setting and by_address.host_is_address
    assert check_url("http://[::1]:8/x", allowed, resolve=no_resolver).connect_address == (
        ipaddress.ip_address("::1")
    )
    # An address entry allows that address under any name, and only that address.
    check_url("http://other.plant/", allowed, resolve=resolver_to("10.0.0.9"))
    with pytest.raises(UnsafeWebhookURL, match="10.0.0.10"):
        check_url("http://other.plant/", allowed, resolve=resolver_to("10.0.0.9", "10.0.0.10"))
    # Other private hosts stay refused.
    for url in ("http://10.0.0.10/", "http://127.0.0.1/", "http://[::2]/"):
        with pytest.raises(UnsafeWebhookURL):
            check_url(url, allowed, resolve=no_resolver)


def test_resolution_failures_are_retryable() -> None:
    def failing(host: str, port: int) -> list[str]:
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    with pytest.raises(UnsafeWebhookURL, match="does not resolve") as refused:
        check_url("https://hooks.example/", (), resolve=failing)
    assert refused.value.retryable
    with pytest.raises(UnsafeWebhookURL, match="no address") as empty:
        check_url("https://hooks.example/", (), resolve=resolver_to())
    assert empty.value.retryable
    with pytest.raises(UnsafeWebhookURL, match="not an address") as garbage:
        check_url("https://hooks.example/", (), resolve=resolver_to("localhost"))
    assert not garbage.value.retryable
