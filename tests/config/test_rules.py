"""The rule helpers: each check's predicate and the requirement text it reports."""

import dataclasses

import pytest

from gmonet_jax.config.rules import (
    ANY_VALUE,
    POSITIVE,
    UNIT,
    Check,
    at_least,
    check_of,
    in_interval,
    one_of,
    or_none,
    rule,
    rules_of,
)


@pytest.mark.parametrize("check,text,good,bad", [
    (POSITIVE, "must be > 0", [1e-9, 3], [0, -1]),
    (at_least(3), "must be >= 3", [3, 4], [2]),
    (UNIT, "must be in (0, 1]", [1, 0.5], [0, 1.01]),
    (in_interval(0, 1, high_open=True), "must be in [0, 1)", [0, 0.99], [1, -0.1]),
    (in_interval(0, 180), "must be in [0, 180]", [0, 180], [181]),
    (one_of("a", "b"), "must be one of ['a', 'b']", ["a"], ["c"]),
    (or_none(POSITIVE), "must be None or > 0", [None, 2], [0]),
])
def test_checks_accept_refuse_and_say_what_they_require(check, text, good, bad):
    assert check.requirement == text
    assert all(check.predicate(v) for v in good)
    assert not any(check.predicate(v) for v in bad)


def test_rule_keeps_the_check_in_the_field_and_wants_one():
    @dataclasses.dataclass(frozen=True)
    class Section:
        a: int = rule(1, POSITIVE)
        b: bool = rule(True, ANY_VALUE)

    fields = {f.name: f for f in dataclasses.fields(Section)}
    assert check_of(fields["a"]) is POSITIVE and check_of(fields["b"]) is ANY_VALUE
    assert rules_of(Section) == {"a": POSITIVE}  # ANY_VALUE is no rule
    assert Section() == Section(1, True)
    with pytest.raises(TypeError, match="must be a Check"):
        rule(1, None)
    assert isinstance(ANY_VALUE, Check) and ANY_VALUE.predicate(object())
