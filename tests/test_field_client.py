"""The field client rides through a restart of the service (issue #32): retries with backoff
over a time window, on unreachable service or a proxy's 502 / 503 / 504, never on a refusal."""

from __future__ import annotations

import httpx
import pytest

from clusterte.field import FieldClient, FieldRequestError


class FakeClock:
    def __init__(self) -> None:
        self.now, self.pauses = 0.0, []

    def sleep(self, seconds: float) -> None:
        self.pauses.append(seconds)
        self.now += seconds

    def __call__(self) -> float:
        return self.now


def client_failing(n_failures: int, failure, window: float = 90.0):
    """A client whose first ``n_failures`` requests fail with ``failure`` (an exception class
    or a status code), then get ``{"ok": true}``."""
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        if len(calls) <= n_failures:
            if isinstance(failure, int):
                return httpx.Response(failure, json={"detail": "starting"})
            raise failure("service down", request=request)
        return httpx.Response(200, json={"ok": True})

    clock = FakeClock()
    client = FieldClient(
        "http://field.test",
        retry_window=window,
        transport=httpx.MockTransport(handler),
        sleep=clock.sleep,
        clock=clock,
    )
    return client, calls, clock


def test_a_restart_within_the_window_is_ridden_through_with_backoff():
    client, calls, clock = client_failing(12, httpx.ConnectError)
    assert client.health() == {"ok": True}
    assert len(calls) == 13 and client.attempts == 13
    assert clock.pauses[:5] == pytest.approx([0.2, 0.4, 0.8, 1.6, 3.2])
    assert max(clock.pauses) == 5.0  # capped
    assert 20 < clock.now <= 90  # a 20 s restart fits in the default window


def test_a_service_down_longer_than_the_window_raises_its_error():
    client, calls, clock = client_failing(10_000, httpx.ConnectError, window=30.0)
    with pytest.raises(httpx.ConnectError):
        client.health()
    assert clock.now <= 30.0 and len(calls) > 5


def test_a_proxy_unavailable_is_retried_and_a_refusal_is_not():
    client, calls, _ = client_failing(3, 503)
    assert client.health() == {"ok": True} and len(calls) == 4
    client, calls, _ = client_failing(3, 422)
    with pytest.raises(FieldRequestError) as err:
        client.health()
    assert err.value.status == 422 and len(calls) == 1


def test_no_window_means_one_attempt():
    client, calls, clock = client_failing(1, httpx.ConnectError, window=0.0)
    with pytest.raises(httpx.ConnectError):
        client.health()
    assert len(calls) == 1 and clock.pauses == []


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="retry_window"):
        FieldClient("http://field.test", retry_window=-1)
