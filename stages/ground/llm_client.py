"""A small chat-completions client (OpenAI, vLLM, Ollama, llama.cpp server) on httpx.

Proxies come from the environment as in the openai SDK (httpx `trust_env`: HTTPS_PROXY, HTTP_PROXY,
ALL_PROXY, NO_PROXY), unless `trust_env=False`. Every request says `User-Agent: oval-prompt/<version>`.

Retries connection errors, timeouts, 408, 409, 429 and >= 500, and 200 answers whose body is not a
chat completion. The wait honours `retry-after-ms` / `Retry-After` when the server sends one, else it is
exponential backoff with jitter. Besides `max_retries` per request, a retry budget caps the retries of
the whole client, so a dead server costs a bounded number of attempts per run, not per item.

A response body is read incrementally and refused past `max_response_bytes` (never held whole), and a
request past `timeout_s` in all is a timeout even when the server drips bytes. Neither error messages nor
answers carry the API key or the base URL: an answer that echoes them is scrubbed before anyone reads it.
"""

from __future__ import annotations

import email.utils
import json
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import httpx

from storage.errors import SpecError

RETRY_STATUS = frozenset({408, 409, 429})


class LLMError(Exception):
    """The server could not give an answer (past the retries, or a non-retryable HTTP status: `status`)."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


def user_agent() -> str:
    """`oval-prompt/<version>`: servers and proxies can tell oval's requests apart in their logs."""
    from importlib import metadata

    try:
        version = metadata.version("oval-prompt")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    return f"oval-prompt/{version}"


@dataclass
class ChatResult:
    text: str
    usage: dict[str, int] = field(default_factory=dict)
    finish_reason: str | None = None
    attempts: int = 1
    seconds: float = 0.0


class RetryBudget:
    """Retries left for all requests together; None = unlimited. Thread-safe."""

    def __init__(self, total: int | None):
        self.total = total
        self.used = 0
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            if self.total is not None and self.used >= self.total:
                return False
            self.used += 1
            return True


def retry_after_s(headers: httpx.Headers, now: float | None = None) -> float | None:
    """Seconds the server asks to wait: `retry-after-ms`, else `Retry-After` (seconds or an HTTP date)."""
    ms = headers.get("retry-after-ms")
    if ms is not None:
        try:
            return max(0.0, float(ms) / 1000.0)
        except ValueError:
            pass
    ra = headers.get("retry-after")
    if ra is None:
        return None
    try:
        return max(0.0, float(ra))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(ra)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


class _Retryable(Exception):
    def __init__(self, message: str, wait_s: float | None = None):
        super().__init__(message)
        self.wait_s = wait_s


class ChatClient:
    """POST {base_url}/chat/completions with retries. Safe to share between threads."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout_s: float = 60.0,
        connect_timeout_s: float = 10.0,
        max_concurrency: int = 8,
        max_retries: int = 4,
        retry_budget: int | None = 200,
        backoff_s: float = 0.5,
        backoff_max_s: float = 30.0,
        max_retry_after_s: float = 120.0,
        max_response_bytes: int = 256 * 1024,
        trust_env: bool = True,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
        rng: Callable[[], float] = random.random,
    ):
        if max_concurrency < 1:
            raise ValueError("max_concurrency must be >= 1")
        if max_retries < 0:
            raise ValueError("max_retries must be >= 0")
        if max_response_bytes < 1:
            raise ValueError("max_response_bytes must be >= 1")
        self.max_response_bytes = max_response_bytes
        self.timeout_s = timeout_s
        self._url = base_url.rstrip("/") + "/chat/completions"
        api_key = api_key.strip() if api_key else api_key
        if api_key and any(c.isspace() for c in api_key):
            raise SpecError("[grounding] the API key contains whitespace; check the environment variable that holds it")
        # Scrub the key and URL from every message, also in their escaped (repr) forms.
        self._secrets = [s for v in (api_key, base_url.rstrip("/")) if v for s in {v, repr(v)[1:-1]}]
        headers = {"Content-Type": "application/json", "User-Agent": user_agent()}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._http = httpx.Client(
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=min(connect_timeout_s, timeout_s)),
            limits=httpx.Limits(max_connections=max_concurrency, max_keepalive_connections=max_concurrency),
            transport=transport,
            # As the openai SDK: HTTPS_PROXY / HTTP_PROXY / ALL_PROXY / NO_PROXY (and SSL_CERT_FILE) apply.
            trust_env=trust_env,
        )
        self._slots = threading.BoundedSemaphore(max_concurrency)
        self.max_retries = max_retries
        self.budget = RetryBudget(retry_budget)
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.max_retry_after_s = max_retry_after_s
        self._sleep = sleep
        self._rng = rng
        self._lock = threading.Lock()
        self.counters = {"requests": 0, "retries": 0, "failures": 0, "prompt_tokens": 0, "completion_tokens": 0}

    # -- public ---------------------------------------------------------------------------------------

    def complete(self, body: dict[str, Any]) -> ChatResult:
        """One chat completion (retried as needed); raises LLMError when none could be had."""
        start = time.perf_counter()
        attempt = 0
        while True:
            attempt += 1
            try:
                result = self._once(body)
            except _Retryable as exc:
                if attempt > self.max_retries:
                    self._count("failures")
                    raise LLMError(f"no answer after {attempt} attempts: {self._scrub(str(exc))}") from None
                if not self.budget.take():
                    self._count("failures")
                    raise LLMError(
                        f"retry budget of {self.budget.total} spent; last error: {self._scrub(str(exc))}"
                    ) from None
                self._count("retries")
                self._sleep(self._wait(attempt, exc.wait_s))
                continue
            except LLMError:
                self._count("failures")
                raise
            result.attempts = attempt
            result.seconds = time.perf_counter() - start
            return result

    def close(self) -> None:
        self._http.close()

    # -- internals ------------------------------------------------------------------------------------

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def _scrub(self, text: str) -> str:
        return self.scrub(text)[:500]

    def scrub(self, text: str) -> str:
        """`text` without the API key and base URL (also in their escaped forms)."""
        for s in self._secrets:
            text = text.replace(s, "***")
        return text

    def _wait(self, attempt: int, server_wait: float | None) -> float:
        if server_wait is not None and server_wait <= self.max_retry_after_s:
            return server_wait
        delay = min(self.backoff_max_s, self.backoff_s * 2.0 ** (attempt - 1))
        return delay * (1.0 - 0.25 * self._rng())

    def _once(self, body: dict[str, Any]) -> ChatResult:
        with self._slots:
            self._count("requests")
            deadline = time.monotonic() + self.timeout_s
            try:
                with self._http.stream("POST", self._url, content=json.dumps(body).encode()) as resp:
                    status = resp.status_code
                    data = self._read_body(resp, deadline)
            except httpx.TimeoutException as exc:
                raise _Retryable(f"timeout ({type(exc).__name__})") from None
            except httpx.TransportError as exc:
                raise _Retryable(f"connection error ({type(exc).__name__}: {exc})") from None
        text = data.decode("utf-8", "replace")
        if status in RETRY_STATUS or status >= 500:
            raise _Retryable(f"HTTP {status}: {text[:200]}", retry_after_s(resp.headers))
        if status >= 400:
            raise LLMError(f"HTTP {status} (not retried): {self._scrub(text[:300])}", status=status)
        return self._parse(data)

    def _read_body(self, resp: httpx.Response, deadline: float) -> bytes:
        """The (decoded) body, read in chunks: past max_response_bytes it is an LLMError (not retried: the
        same question would give as long an answer); past timeout_s in all, a timeout."""
        limit = self.max_response_bytes
        declared = resp.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit and resp.status_code < 400:
            raise LLMError(f"response body of {int(declared)} bytes is over max_response_bytes = {limit}")
        chunks: list[bytes] = []
        size = 0
        for chunk in resp.iter_bytes():
            size += len(chunk)
            if size > limit:
                if resp.status_code >= 400:
                    break  # an error page: its start is enough
                raise LLMError(f"response body is over max_response_bytes = {limit} (not read further)")
            chunks.append(chunk)
            if time.monotonic() > deadline:
                raise httpx.ReadTimeout("the response took longer than timeout_s in all")
        return b"".join(chunks)

    def _parse(self, data: bytes) -> ChatResult:
        try:
            parsed = json.loads(data)
            choice = parsed["choices"][0]
            content = choice["message"].get("content")
            if content is not None and not isinstance(content, str):
                raise TypeError("content is not text")
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            raise _Retryable(f"malformed chat-completion body: {data[:200]!r}") from None
        usage = parsed.get("usage") or {}
        try:
            u = {k: max(0, int(usage.get(k) or 0)) for k in ("prompt_tokens", "completion_tokens")}
        except (TypeError, ValueError, AttributeError, OverflowError):
            u = {"prompt_tokens": 0, "completion_tokens": 0}
        with self._lock:
            self.counters["prompt_tokens"] += u["prompt_tokens"]
            self.counters["completion_tokens"] += u["completion_tokens"]
        finish = choice.get("finish_reason")
        return ChatResult(text=self.scrub(content or ""), usage=u,
                          finish_reason=finish if isinstance(finish, str) else None)
