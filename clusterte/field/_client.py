"""A robot's client of the field service (httpx)."""

from __future__ import annotations

import math
import time
from typing import Any

import httpx
import numpy as np

from clusterte.adapt import Decision

__all__ = ["FieldClient", "FieldRequestError", "RemoteSession"]


class FieldRequestError(RuntimeError):
    """The service refused a request: ``status`` and the service's ``detail``."""

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(f"{status}: {detail}")
        self.status, self.detail = status, detail


def _floats(values) -> list[float]:
    return [float(x) for x in np.asarray(values, dtype=np.float64).ravel()]


class FieldClient:
    """HTTP client of ``clusterte serve``.

    A robot rides through a restart of the service: a request that cannot reach it (connection
    refused or reset, a timeout, or a 502 / 503 / 504 from a proxy in front of it) is retried
    with exponential backoff until ``retry_window`` seconds have passed since its first
    attempt. Every request is safe to retry: the service answers a repeated act or observe as
    it answered the first.

    Parameters
    ----------
    url : str
        e.g. ``"http://127.0.0.1:8765"``.
    token : str, optional
        The service's bearer token (``CLUSTERTE_TOKEN``).
    timeout : float, default=60
        Seconds per attempt.
    retry_window : float, default=90
        Seconds over which an unreachable service is retried (0: one attempt). The service
        takes about 20 s to start on a 2-core machine.
    max_backoff : float, default=5
        Longest pause between two attempts (the pauses go 0.2, 0.4, 0.8, ... s up to it).
    verify : bool or str, default=True
        For an ``https`` url: check the service's certificate against the system's CAs
        (True), a CA bundle (a PEM file's path, e.g. a self-signed service certificate), or
        not at all (False: only for a test).
    """

    RETRY_STATUS = (502, 503, 504)

    def __init__(
        self,
        url: str,
        token: str | None = None,
        timeout: float = 60.0,
        retry_window: float = 90.0,
        max_backoff: float = 5.0,
        verify: bool | str = True,
        *,
        transport: httpx.BaseTransport | None = None,
        sleep=time.sleep,
        clock=time.monotonic,
    ) -> None:
        if retry_window < 0 or max_backoff <= 0:
            raise ValueError("retry_window must be >= 0 and max_backoff > 0 seconds")
        service_host = httpx.URL(url).host

        def authorize(request: httpx.Request) -> None:
            # On every request, redirects included (httpx drops the header when a redirect
            # changes the port, as the front's do), but only to the service's own host.
            if token and request.url.host == service_host:
                request.headers["Authorization"] = f"Bearer {token}"

        if isinstance(verify, str):
            import ssl

            verify = ssl.create_default_context(cafile=verify)
        # A front (`clusterte serve --workers N`) redirects (307) a session's requests to the
        # worker that plans it.
        self.http = httpx.Client(
            base_url=url,
            event_hooks={"request": [authorize]},
            timeout=timeout,
            transport=transport,
            verify=verify,
            follow_redirects=True,
        )
        self.retry_window, self.max_backoff = float(retry_window), float(max_backoff)
        self._sleep, self._clock = sleep, clock
        self.attempts = 0  # every attempt this client made (retries included)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> FieldClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _send(
        self, method: str, path: str, json: dict | None, fallback: str | None = None
    ) -> httpx.Response:
        start, pause = self._clock(), 0.2
        while True:
            self.attempts += 1
            try:
                r = self.http.request(method, path, json=json)
                if r.status_code not in self.RETRY_STATUS:
                    return r
                failure: Exception | httpx.Response = r
            except httpx.TransportError as err:
                failure = err
            if fallback is not None and path != fallback:
                path = fallback  # a worker is unreachable: the front knows who serves now
                continue
            if self._clock() + pause - start > self.retry_window:
                if isinstance(failure, httpx.Response):
                    return failure
                raise failure
            self._sleep(pause)
            pause = min(2 * pause, self.max_backoff)

    def request(
        self, method: str, path: str, json: dict | None = None, fallback: str | None = None
    ) -> dict:
        """``path`` (relative to the service's url, or absolute); with ``fallback``, the path
        tried when ``path`` cannot be reached."""
        r = self._send(method, path, json, fallback)
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text
            raise FieldRequestError(r.status_code, detail)
        return r.json()

    def health(self) -> dict:
        return self.request("GET", "/health")

    def models(self) -> dict:
        return self.request("GET", "/models")

    def open(
        self,
        robot_id: str,
        method: str,
        repertoire_id: str,
        model: int | str = "current",
        seed: int = 0,
        replicate: int = 0,
    ) -> RemoteSession:
        record = self.request(
            "POST",
            "/sessions",
            {
                "robot_id": robot_id,
                "method": method,
                "repertoire_id": repertoire_id,
                "model": model,
                "seed": seed,
                "replicate": replicate,
            },
        )
        return RemoteSession(self, record)


class RemoteSession:
    """A session on the service, with :class:`~clusterte.adapt.AdaptationSession`'s ``act`` and
    ``observe``: :func:`clusterte.adapt.episode.drive_episode` drives either."""

    def __init__(self, client: FieldClient, record: dict) -> None:
        self.client, self.record = client, record
        self.session_id: str = record["session_id"]
        self._last: Decision | None = None
        # The worker that plans it (behind a front), asked directly; the front when it is down.
        self._base = record.get("url") or ""

    def _request(self, suffix: str, body: dict | None = None) -> dict:
        path = f"/sessions/{self.session_id}{suffix}"
        if not self._base:
            return self.client.request("POST", path, body)
        return self.client.request("POST", f"{self._base}{path}", body, fallback=path)

    def act(self, pose, target, target_index: int | None = None) -> Decision:
        body = {"pose": _floats(pose), "target": _floats(target), "target_index": target_index}
        d = self._request("/act", body)
        self._last = Decision(
            step=d["step"],
            target_index=d["target_index"],
            policy_id=d["policy_id"],
            params=np.asarray(d["params"], dtype=np.float64),
            mean=np.asarray(d["prediction"]["mean"], dtype=np.float64),
            sd=np.asarray(d["prediction"]["sd"], dtype=np.float64),
            plan_seconds=d["plan_seconds"],
        )
        return self._last

    def observe(
        self,
        policy_id: int,
        outcome,
        start_pose,
        time: float,
        end_pose=None,
        *,
        collision: bool = False,
        flipped: bool = False,
    ) -> dict:
        """Send the measured outcome (non-finite: a lost measurement, sent as null); the step's
        row, with NaN where the service answered null."""
        measured = _floats(outcome)
        body = {
            "policy_id": int(policy_id),
            "outcome": measured if all(math.isfinite(x) for x in measured) else None,
            "start_pose": _floats(start_pose),
            "time": float(time),
            "end_pose": None if end_pose is None else _floats(end_pose),
            "collision": bool(collision),
            "flipped": bool(flipped),
            "step": None if self._last is None else self._last.step,
        }
        row = self._request("/observe", body)
        row.pop("session_id", None)
        return {k: (math.nan if v is None else v) for k, v in row.items()}

    def close(self) -> dict:
        return self._request("/close")
