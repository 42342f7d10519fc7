"""The API key: a stray newline is stripped, inner whitespace refused, escaped forms scrubbed."""

from __future__ import annotations

import pytest
from llm_server import LLMServer, chat

from stages.ground.llm_client import ChatClient
from storage.errors import SpecError


def test_a_key_with_a_trailing_newline_is_stripped_and_sent_clean():
    with LLMServer(lambda body: chat("Objects: mug\nReason: r")) as srv:
        client = ChatClient(srv.base_url, "sk-SECRET123\n", max_retries=0)
        try:
            client.complete({"model": "m", "messages": [{"role": "user", "content": "hi"}]})
        finally:
            client.close()
        assert srv.requests  # the header was valid, the request went out


def test_a_key_with_inner_whitespace_is_refused_without_echoing_it():
    with pytest.raises(SpecError, match="contains whitespace") as info:
        ChatClient("http://127.0.0.1:9", "sk-SEC RET")
    assert "SEC RET" not in str(info.value)


def test_escaped_forms_of_the_key_are_scrubbed():
    client = ChatClient("http://127.0.0.1:9", "sk-SECRET123")
    try:
        assert "SECRET" not in client._scrub("b'Bearer sk-SECRET123' and sk-SECRET123")
    finally:
        client.close()
