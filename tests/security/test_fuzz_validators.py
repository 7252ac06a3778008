"""The two schema validators agree: jsonschema-rs decides, ``jsonschema`` explains (issue 14).

Swapping the fast validator in must not change what any message accepts. Over the fuzz test's
hostile payloads, derived from a good message of every type, both say the same of every
decodable payload; and every payload either decodes or raises ``MessageError``, nothing else.
"""

from __future__ import annotations

import contextlib
import json

import pytest
from hypothesis import given, settings

from common.fabric.exceptions import MessageError
from common.fabric.validation import _fast_validator, _validator, decode_json
from tests.fabric.test_messages import GOOD
from tests.security.test_fuzz import FUZZ, hostile_payloads


@pytest.mark.parametrize("cls", list(GOOD), ids=lambda c: c.__name__)
def test_jsonschema_rs_and_jsonschema_agree_on_hostile_payloads(cls) -> None:
    base = json.loads(json.dumps(GOOD[cls] or {"reason": "test"}))  # Stop's good one is {}
    seen = {"valid": 0, "invalid": 0}

    @settings(FUZZ, max_examples=400)
    @given(hostile_payloads(base))
    def one(data: bytes) -> None:
        try:
            obj = decode_json(data, cls.title())
        except MessageError:
            return
        fast = _fast_validator(cls.SCHEMA).is_valid(obj)
        assert fast == _validator(cls.SCHEMA).is_valid(obj), data[:200]
        seen["valid" if fast else "invalid"] += 1
        with contextlib.suppress(MessageError):  # anything else fails the test
            cls.from_dict(obj)

    one()
    assert seen["invalid"] > 0
