"""compile_fallback: the compile settings tried in order, and the fallback through them."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

from sir_pyg.compile_fallback import (
    CompileGaveUpError,
    FallbackCompiled,
    compile_attempts,
    on_cpu,
)

BASE = {"dynamic": False}


def test_cpp_wrapper_first_on_cpu_with_inductor() -> None:
    cpp, plain = compile_attempts(BASE, {}, None, cpu=True)
    assert cpp == {"dynamic": False, "options": {"cpp_wrapper": True}}
    assert plain == BASE
    # Inductor options given: kept in both, the wrapper added to the first only.
    cpp, plain = compile_attempts(BASE, {"options": {"freezing": True}}, None, cpu=True)
    assert cpp["options"] == {"freezing": True, "cpp_wrapper": True}
    assert plain["options"] == {"freezing": True}
    assert compile_attempts(BASE, {"backend": "inductor"}, None, cpu=True)[0]["options"] == {
        "cpp_wrapper": True
    }


@pytest.mark.parametrize(
    "options, cpu",
    [({}, False), ({"backend": "eager"}, True), ({"mode": "max-autotune"}, True)],
)
def test_no_cpp_wrapper_off_cpu_other_backends_or_a_mode(options: dict, cpu: bool) -> None:
    assert compile_attempts(BASE, options, None, cpu) == [{**BASE, **options}]


def test_cpp_wrapper_forced_either_way() -> None:
    assert len(compile_attempts(BASE, {}, True, cpu=False)) == 2
    assert compile_attempts(BASE, {}, False, cpu=True) == [BASE]
    # the caller's settings override the base, never the other way round
    assert compile_attempts(BASE, {"dynamic": True}, False, cpu=True) == [{"dynamic": True}]


def test_on_cpu() -> None:
    assert on_cpu(nn.Linear(2, 2)) and on_cpu(nn.Identity())


def _backend(fail_with_cpp: bool, fail_without: bool, calls: list[bool]):  # type: ignore[no-untyped-def]
    def backend(gm, example_inputs, options=None):  # type: ignore[no-untyped-def]
        cpp = bool((options or {}).get("cpp_wrapper"))
        calls.append(cpp)
        if (cpp and fail_with_cpp) or (not cpp and fail_without):
            raise RuntimeError("cannot build it here")
        return gm.forward

    return backend


def _double(x: torch.Tensor) -> torch.Tensor:
    return x * 2 + 1


def _fallback(fail_with_cpp: bool, fail_without: bool, calls: list[bool]) -> FallbackCompiled:
    """``_double`` compiled with the C++ wrapper first, through a recording backend."""
    backend = _backend(fail_with_cpp, fail_without, calls)
    attempts = compile_attempts({"backend": backend}, {}, True, True)
    return FallbackCompiled(_double, attempts, "Owner", "thing", "running eagerly")


def test_first_setting_works_no_warning() -> None:
    calls: list[bool] = []
    f = _fallback(False, False, calls)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torch.testing.assert_close(f(torch.ones(3)), torch.full((3,), 3.0))
    assert calls == [True] and f.settings["options"] == {"cpp_wrapper": True}
    assert "Owner.thing" in repr(f)


def test_falls_back_to_the_next_setting_then_gives_up() -> None:
    calls: list[bool] = []
    f = _fallback(True, False, calls)
    x = torch.arange(4.0)
    with pytest.warns(RuntimeWarning, match=r"Owner: the compiled thing failed .*cannot build"):
        torch.testing.assert_close(f(x), _double(x))
    assert calls == [True, False] and "options" not in f.settings
    torch.testing.assert_close(f(x + 1), _double(x + 1))  # settled: no more compiles
    assert calls == [True, False]

    calls.clear()
    g = _fallback(True, True, calls)
    with pytest.warns(RuntimeWarning) as record, pytest.raises(CompileGaveUpError):
        g(x)
    assert [str(w.message).rsplit("; ", 1)[-1] for w in record] == [
        "compiling it without the C++ wrapper",
        "running eagerly",
    ]
    assert calls == [True, False]


def test_needs_a_setting() -> None:
    with pytest.raises(ValueError, match="at least one set of compile settings"):
        FallbackCompiled(_double, [], "Owner", "thing", "running eagerly")
