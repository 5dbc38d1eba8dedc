"""Every contextflow-* flag says what it does and, where it has one, its default (`--help` is the manual)."""

from __future__ import annotations

import argparse

import pytest

from contextflow.model.info import build_parser as model_info_parser
from contextflow.protocol.cli_help import HelpFormatter
from contextflow.server.cli import build_parser as serve_parser
from contextflow.sim_clients.collect import build_parser as collect_parser
from contextflow.sim_clients.evaluate import build_parser as eval_parser
from contextflow.sim_clients.report import build_parser as report_parser
from contextflow.train.cli import build_parser as train_parser

PARSERS = {"contextflow-serve": serve_parser, "contextflow-train": train_parser,
           "contextflow-collect": collect_parser, "contextflow-eval": eval_parser,
           "contextflow-model-info": model_info_parser, "contextflow-report": report_parser}


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_flag_has_help_and_its_default(name):
    parser = PARSERS[name]()
    text = parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        flag = (action.option_strings or [action.dest])[0]  # a positional: its name
        assert action.help and len(action.help) > 3, f"{name} {flag}: no help"
        meaningful = action.default is not None and not isinstance(action.default, bool) \
            and action.default is not argparse.SUPPRESS and not action.required
        if meaningful:
            assert f"(default: {action.default})" in " ".join(text.split()), f"{name} {flag}: default not shown"


def test_unset_defaults_are_not_printed_as_none():
    text = " ".join(serve_parser().format_help().split())
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "(default: 127.0.0.1)" in text and "(default: auto)" in text


def test_the_auth_token_is_not_shown_by_help(monkeypatch):
    monkeypatch.setenv("CONTEXTFLOW_AUTH_TOKEN", "s3cret-token")
    assert "s3cret-token" not in serve_parser().format_help()
    from contextflow.server.cli import parse_args

    assert parse_args([]).auth_token == "s3cret-token"  # still the default when no flag is given


def test_formatter_is_the_shared_one():
    for name in ("contextflow-serve", "contextflow-train", "contextflow-collect", "contextflow-eval"):
        assert PARSERS[name]().formatter_class is HelpFormatter, name
