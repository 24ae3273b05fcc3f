"""`kprc lsp` as an editor drives it: JSON-RPC over the pipes of a `python -m kprlang.cli lsp` process.

One server serves the module (a start costs about half a second). The messages are the wire's, so the
positions checked are what an editor gets: 0-based lines, columns in UTF-16 code units.
`pytest -s tests/test_lsp.py -k transcript` prints the exchange of a session (initialize, a file with an
error, its diagnostic, hover, definition), as JSON-RPC messages.
"""

from __future__ import annotations

import asyncio
import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import ROOT

pytest.importorskip("pygls")

TIMEOUT = 20.0


class Client:
    """A JSON-RPC client over a byte stream pair, with LSP's ``Content-Length`` framing; every message
    sent and received is kept in ``transcript``."""

    def __init__(self, reader, writer):
        self.writer = writer
        self.incoming: queue.Queue = queue.Queue()
        self.transcript: list[tuple[str, dict]] = []
        self.next_id = 0
        threading.Thread(target=self._read, args=(reader,), daemon=True).start()

    def _read(self, reader) -> None:
        while True:
            headers = {}
            while (line := reader.readline()) not in (b"\r\n", b""):
                key, _, value = line.decode("ascii").partition(":")
                headers[key.strip().lower()] = value.strip()
            if not headers:
                self.incoming.put(None)
                return
            self.incoming.put(json.loads(reader.read(int(headers["content-length"]))))

    def send(self, message: dict) -> None:
        message = {"jsonrpc": "2.0", **message}
        self.transcript.append(("client", message))
        self.send_raw(frame(message))

    def send_raw(self, data: bytes) -> None:
        """Bytes as they are, in one write (framed or not)."""
        self.writer.write(data)
        self.writer.flush()

    def receive(self, match) -> dict:
        """The next message for which ``match`` is true (the others are kept in the transcript only)."""
        deadline = time.monotonic() + TIMEOUT
        while True:
            try:
                message = self.incoming.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"the server sent nothing awaited in {TIMEOUT:.0f} s") from None
            assert message is not None, "the server closed the connection"
            self.transcript.append(("server", message))
            if match(message):
                return message

    def request(self, method: str, params) -> dict:
        response = self.response(self.send_request(method, params))
        assert "error" not in response, response["error"]
        return response["result"]

    def send_request(self, method: str, params) -> int:
        """Send a request; its id."""
        self.next_id += 1
        self.send({"id": self.next_id, "method": method, "params": params})
        return self.next_id

    def response(self, ident: int | None) -> dict:
        """The response to request ``ident`` (None: an error response to no request)."""
        return self.receive(lambda m: m.get("id") == ident and "method" not in m)

    def notify(self, method: str, params) -> None:
        self.send({"method": method, "params": params})

    def diagnostics(self, uri: str) -> list[dict]:
        message = self.receive(lambda m: m.get("method") == "textDocument/publishDiagnostics"
                               and m["params"]["uri"] == uri)
        return message["params"]["diagnostics"]

    def initialize(self, related: bool = True) -> dict:
        """``related``: whether the client shows a diagnostic's related information (its hint)."""
        capabilities = {"textDocument": {"publishDiagnostics": {"relatedInformation": related},
                                         "hover": {"contentFormat": ["markdown"]}},
                        "general": {"positionEncodings": ["utf-16"]}}
        result = self.request("initialize", {"processId": os.getpid(), "rootUri": None, "capabilities": capabilities})
        self.notify("initialized", {})
        return result

    def open(self, uri: str, text: str) -> list[dict]:
        self.notify("textDocument/didOpen",
                    {"textDocument": {"uri": uri, "languageId": "kpr", "version": 1, "text": text}})
        return self.diagnostics(uri)

    def change(self, uri: str, text: str, version: int) -> list[dict]:
        self.notify("textDocument/didChange", {"textDocument": {"uri": uri, "version": version},
                                               "contentChanges": [{"text": text}]})
        return self.diagnostics(uri)

    def at(self, method: str, uri: str, line: int, character: int):
        return self.request(method, {"textDocument": {"uri": uri}, "position": {"line": line, "character": character}})


def frame(message: dict) -> bytes:
    """A JSON-RPC message with LSP's framing."""
    body = json.dumps(message).encode("utf-8")
    return b"Content-Length: %d\r\n\r\n%s" % (len(body), body)


class Server(subprocess.Popen):
    """A `python -m kprlang.cli lsp` process; its standard error goes to a file (no pipe to fill and block
    it), read back by `log`."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        self.stderr_file = tempfile.TemporaryFile()
        super().__init__([sys.executable, "-m", "kprlang.cli", "lsp", *args], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=self.stderr_file, env=env, cwd=ROOT)

    def log(self) -> str:
        """What the server wrote on its standard error so far."""
        self.stderr_file.seek(0)
        return self.stderr_file.read().decode("utf-8", "replace")


_start = Server


@pytest.fixture(scope="module")
def server():
    proc = _start()
    client = Client(proc.stdout, proc.stdin)
    client.initialize(related=False)
    yield client
    proc.kill()
    proc.wait()


HEAD = 'env goalgrid "kpr/GoalGrid-v0" { size = 7 }\n'
TEXT = (HEAD
        + 'main TM "find the orange star" {\n'
        + '    reward = 10 * reach(color=orange, shape=star) - 1\n'
        + '}\n'
        + 'task T1 "find the orange object" { reward = 10 * reach(color=orange) - 1 }\n'
        + 'task T2 "a hand-written policy" { policy = rule("rules:avoid") }\n'
        + 'rules high {\n'
        + '    r1: TM -> T1\n'
        + '    r2: TM -> !T2\n'
        + '}\n'
        + 'rules low = high[r2]\n'
        + 'experiment { levels = [low, high] }\n')


def _uri(name: str) -> str:
    return (ROOT / "tests" / name).as_uri()


def _at(text: str, needle: str, offset: int = 0) -> tuple[int, int]:
    """0-based (line, character) of the first ``needle``, plus ``offset`` (lines of ASCII before it)."""
    for i, line in enumerate(text.split("\n")):
        if needle in line:
            return i, line.index(needle) + offset
    raise AssertionError(needle)


def _range(start: tuple[int, int], length: int) -> dict:
    line, character = start
    return {"start": {"line": line, "character": character}, "end": {"line": line, "character": character + length}}


def test_transcript_of_a_session():
    """initialize, didOpen of a file with an error, its diagnostic, hover, definition, shutdown, exit;
    the messages are printed (`pytest -s`)."""
    proc = _start()
    client = Client(proc.stdout, proc.stdin)
    try:
        caps = client.initialize()["capabilities"]
        assert caps["textDocumentSync"]["change"] == 1  # whole documents
        for feature in ("hoverProvider", "definitionProvider", "completionProvider", "documentSymbolProvider",
                        "documentFormattingProvider"):
            assert caps[feature], feature
        uri = _uri("transcript.kpr")
        text = TEXT.replace("!T2", "!T2 & T9")
        (d,) = client.open(uri, text)
        assert (d["code"], d["source"], d["severity"], d["message"]) == ("E102", "kprc", 1, "undefined task 'T9'")
        assert d["range"] == _range(_at(text, "T9"), 2)
        assert d["relatedInformation"] == [{"location": {"uri": uri, "range": d["range"]},
                                            "message": "hint: declared tasks: T1, T2, TM"}]
        hover = client.at("textDocument/hover", uri, *_at(text, "TM -> T1", 6))
        assert hover["contents"]["value"].startswith("**task T1**: find the orange object")
        assert hover["range"] == _range(_at(text, "TM -> T1", 6), 2)
        target = client.at("textDocument/definition", uri, *_at(text, "TM -> T1", 8))  # the cursor just after T1
        assert target == {"uri": uri, "range": _range(_at(text, 'T1 "find'), 2)}
        assert client.request("shutdown", None) is None
        client.notify("exit", None)
        assert proc.wait(timeout=TIMEOUT) == 0
    finally:
        proc.kill()
        proc.wait()
    for who, message in client.transcript:  # one message a line, as sent: --> to the server, <-- from it
        print("-->" if who == "client" else "<--", json.dumps(message, ensure_ascii=False))


def test_diagnostics_follow_the_text_and_honour_suppressions(server):
    uri = _uri("edited.kpr")
    unused = TEXT + 'task T3 "never used" { reward = reach(color=blue) }\n'
    (d,) = server.open(uri, unused)
    assert (d["code"], d["severity"], d["tags"]) == ("W205", 2, [1])  # a warning, faded as unnecessary
    assert d["range"] == _range(_at(unused, 'T3 "never'), 2)
    assert d["message"].startswith("task 'T3' is used by no formula\nhint: ")  # the client shows no related info
    assert server.change(uri, unused.replace("blue) }", "blue) }  # noqa: W205"), 2) == []
    assert [d["code"] for d in server.change(uri, "# kprc: allow W205\n" + unused, 3)] == []
    broken = TEXT.replace("r1: TM -> T1", "r1: TM -> T1 &")
    (d,) = server.change(uri, broken, 4)
    assert d["code"] == "E001" and d["range"] == _range(_at(broken, "T1 &", 3), 1)  # at the `&` left without its operand
    assert server.change(uri, TEXT, 5) == []  # the error fixed
    server.notify("textDocument/didSave", {"textDocument": {"uri": uri}})
    assert server.diagnostics(uri) == []
    server.notify("textDocument/didClose", {"textDocument": {"uri": uri}})
    assert server.diagnostics(uri) == []


def test_columns_are_utf16_code_units(server):
    """An emoji is two UTF-16 code units, an accented letter one: ranges and positions count them so."""
    uri = _uri("unicode.kpr")
    line = 'task T3 "évite 🙂 le bleu" { reward = -10 * reach(colour=blue) }'
    text = TEXT.replace("r2: TM -> !T2", "r2: TM -> !T2 & !T3") + line + "\n"
    (d,) = server.open(uri, text)
    before = line[:line.index("colour")]
    assert d["code"] == "E106"
    assert d["range"] == _range((text.count("\n") - 1, len(before.encode("utf-16-le")) // 2), len("colour"))
    assert len(before.encode("utf-16-le")) // 2 == len(before) + 1
    reach = len(line[:line.index("reach")].encode("utf-16-le")) // 2
    hover = server.at("textDocument/hover", uri, text.count("\n") - 1, reach + 2)
    assert hover["contents"]["value"].startswith("**event reach**(color, shape, letter)")
    assert hover["range"] == _range((text.count("\n") - 1, reach), len("reach"))


def test_hover(server):
    uri = _uri("hover.kpr")
    assert server.open(uri, TEXT) == []

    def hover(needle: str, offset: int = 0) -> str | None:
        result = server.at("textDocument/hover", uri, *_at(TEXT, needle, offset))
        return result and result["contents"]["value"]

    main = hover("TM ")  # on its declaration
    assert main.startswith("**main task TM**: find the orange star")
    assert "reward = 10 * reach(color=orange, shape=star) - 1" in main
    assert "policy = train(dqn)" in main  # the default, said so
    assert 'policy = rule("rules:avoid")' in hover("!T2", 1)
    reach = hover("reach(color=orange)")
    assert "the agent steps onto an object" in reach and "- `color`: one of orange, blue, green, purple" in reach
    assert hover("color=orange)") == "argument `color` of event `reach`: one of orange, blue, green, purple"
    assert hover("low, high") == "```kpr\nrules low = high[r2]\n```"
    assert hover("high]").startswith("**rules high**: 2 formulas\n\n```kpr\nr1: TM -> T1\nr2: TM -> !T2\n```")
    assert hover("r2]") == "```kpr\nr2: TM -> !T2\n```"
    assert hover("find the orange star") is None  # a description names nothing


def test_definition(server):
    uri = _uri("definition.kpr")
    text = TEXT + "rules some = sample(high, formulas = 1, draws = 1)\nrules odd = high[r1, r7]\n"
    assert [d["code"] for d in server.open(uri, text)] == ["E103"]  # r7

    def target(needle: str, offset: int = 0):
        result = server.at("textDocument/definition", uri, *_at(text, needle, offset))
        return result and (result["range"]["start"]["line"], result["range"]["start"]["character"])

    assert target("TM -> !T2", 7) == _at(text, 'T2 "a hand')  # a task, from a formula
    assert target("low, high") == _at(text, "low =")  # rule sets, from the experiment's levels
    assert target("high, formulas") == _at(text, "high {")  # from a sample
    assert target("high[r2]") == _at(text, "high {")  # from a subset
    assert target("r2]") == _at(text, "r2: TM")  # a formula, from a subset's members
    assert target("r7]") is None  # undefined
    assert target("reach(color=orange)") is None  # a built-in environment's event is declared nowhere here


ENV_DECLARED = ('env cartpole "CartPole-v1" {\n'
                '    actions = [push_left, push_right]\n'
                '    observation = vector\n'
                '    event upright "the pole within 6 degrees of vertical"\n'
                '    event cart_in(zone = [center, left, right]): flag "the cart in that third of the track"\n'
                '}\n'
                'main TM "balance" { reward = upright + cart_in(zone=center) }\n')


def test_events_of_an_environment_the_file_declares(server):
    uri = _uri("declared.kpr")
    assert server.open(uri, ENV_DECLARED) == []
    hover = server.at("textDocument/hover", uri, *_at(ENV_DECLARED, "upright +"))
    assert hover["contents"]["value"].startswith("**event upright**() of env cartpole: a flag")
    assert "the pole within 6 degrees of vertical" in hover["contents"]["value"]
    target = server.at("textDocument/definition", uri, *_at(ENV_DECLARED, "upright +"))
    assert target["range"] == _range(_at(ENV_DECLARED, 'upright "the'), len("upright"))
    target = server.at("textDocument/definition", uri, *_at(ENV_DECLARED, "zone=center"))
    assert target["range"] == _range(_at(ENV_DECLARED, "zone = ["), len("zone"))
    values = server.at("textDocument/completion", uri, *_at(ENV_DECLARED, "zone=center", len("zone=")))
    assert [i["label"] for i in values["items"]] == ["center", "left", "right"]


def test_completion(server):
    uri = _uri("completion.kpr")
    assert server.open(uri, TEXT) == []

    def labels(text: str, needle: str, offset: int) -> list[str]:
        return [i["label"] for i in server.at("textDocument/completion", uri, *_at(text, needle, offset))["items"]]

    assert labels(TEXT, "r1: TM -> T1", len("r1: TM -> ")) == ["TM", "T1", "T2"]  # in a formula
    assert labels(TEXT, "10 * reach(color=orange, shape", len("10 * ")) == ["reach"]  # in a reward
    assert labels(TEXT, "shape=star", 0) == ["shape", "letter"]  # the arguments not given yet
    assert labels(TEXT, "shape=star", len("shape=")) == ["star", "diamond", "circle", "square"]
    assert labels(TEXT, 'rule("rules', len('rule("')) == []  # inside a string
    assert labels(TEXT, "size = 7", len("size = ")) == []  # an env setting
    # strings and comments say nothing about where the cursor is
    quoted = TEXT.replace('task T1 "find the orange object" {', 'task T1 "a {brace" {  # reward = (\n   ')
    server.change(uri, quoted, 2)
    assert labels(quoted, "reach(color=orange) - 1 }", len("reach(color=")) == ["orange", "blue", "green", "purple"]
    # while the text being typed does not parse, the names come from the last version that did
    typing = TEXT.replace("r2: TM -> !T2", "r2: TM -> !T2 & (")
    assert server.change(uri, typing, 3)[0]["code"] == "E001"
    assert labels(typing, "!T2 & (", len("!T2 & (")) == ["TM", "T1", "T2"]
    typing = TEXT.replace("shape=star) - 1", "shape=star, letter=) - 1")
    server.change(uri, typing, 4)
    assert labels(typing, "letter=)", len("letter=")) == ["T", "O", "A", "X"]


def test_completion_of_a_positional_argument(server):
    """`arrive(stall)`: inside its parentheses, its one argument's name and its values."""
    uri = _uri("positional.kpr")
    text = 'env foodcourt\nmain TM "serve" { reward = 10 * complete + arrive() }\n'
    server.open(uri, text)
    items = server.at("textDocument/completion", uri, *_at(text, "arrive()", len("arrive(")))["items"]
    assert [(i["label"], i.get("insertText")) for i in items[:2]] == [("place", "place="), ("stall", None)]
    assert [i["label"] for i in items[1:]] == ["stall", "table", "tray_return", "other_stall", "other_table"]


def test_document_symbols(server):
    uri = _uri("symbols.kpr")
    server.open(uri, TEXT)
    symbols = server.request("textDocument/documentSymbol", {"textDocument": {"uri": uri}})
    outline = [(s["name"], s["kind"], s.get("detail"), [c["name"] for c in s.get("children", [])]) for s in symbols]
    assert outline == [
        ("goalgrid", 2, "env", []),
        ("TM", 12, "main: find the orange star", []),
        ("T1", 12, "find the orange object", []),
        ("T2", 12, "a hand-written policy", []),
        ("high", 3, "2 formulas", ["r1", "r2"]),
        ("low", 3, "= high[r2]", []),
        ("experiment", 19, None, []),
    ]
    high = symbols[4]
    assert high["range"]["start"] == {"line": 6, "character": 0} and high["range"]["end"] == {"line": 9, "character": 1}
    assert high["selectionRange"] == _range(_at(TEXT, "high {"), 4)
    assert high["children"][1]["detail"] == "TM -> !T2"


def _apply(text: str, edits: list[dict]) -> str:
    """``text`` with the (ASCII) edits applied, the last first."""
    lines = text.split("\n")
    offsets = [sum(len(line) + 1 for line in lines[:i]) for i in range(len(lines) + 1)]
    for e in sorted(edits, key=lambda e: (e["range"]["start"]["line"], e["range"]["start"]["character"]), reverse=True):
        start, end = (offsets[e["range"][k]["line"]] + e["range"][k]["character"] for k in ("start", "end"))
        text = text[:start] + e["newText"] + text[end:]
    return text


@pytest.mark.parametrize("where", ["middle", "end"])
def test_formatting(server, where):
    """kprc fmt's layout, as one edit of the lines from the first that changes to the last; a file that
    does not parse gets none."""
    from kprlang.fmt import format_text

    uri = _uri(f"format-{where}.kpr")
    formatted = format_text(TEXT)
    messy = formatted.replace('task T1 "find', 'task   T1"find').replace("r1: TM -> T1", "r1 :TM->T1")
    if where == "end":
        messy = messy.rstrip("\n")  # the last line changes too: it gets its newline
    server.open(uri, messy)

    def formatting() -> list[dict]:
        return server.request("textDocument/formatting",
                              {"textDocument": {"uri": uri}, "options": {"tabSize": 4, "insertSpaces": True}})

    (edit,) = formatting()
    assert _apply(messy, [edit]) == formatted
    lines = messy.split("\n")
    end = ({"line": len(lines) - 1, "character": len(lines[-1])} if where == "end"
           else {"line": _at(messy, "r1 :TM")[0] + 1, "character": 0})
    assert edit["range"] == {"start": {"line": _at(messy, "task   T1")[0], "character": 0}, "end": end}
    server.change(uri, formatted, 2)
    assert formatting() == []  # formatted already
    server.change(uri, messy.replace("r2:", "r2 TM"), 3)
    assert formatting() == []  # a syntax error: no edit


def test_tcp():
    with socket.socket() as s:  # a free port (a race with other processes, unlikely)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = _start("--tcp", "--port", str(port))
    try:
        deadline = time.monotonic() + TIMEOUT
        while True:
            try:
                conn = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT)
                break
            except ConnectionRefusedError:
                assert time.monotonic() < deadline and proc.poll() is None, proc.log()
                time.sleep(0.05)
        with conn:
            client = Client(conn.makefile("rb"), conn.makefile("wb"))
            client.initialize()
            assert [d["code"] for d in client.open(_uri("tcp.kpr"), "env nowhere\n")] == ["E004", "E104"]
            assert "Traceback" not in _close(proc, client)
    finally:
        proc.kill()
        proc.wait()


def test_without_pygls_a_clear_error(monkeypatch, capsys):
    from kprlang.cli import main

    monkeypatch.setitem(sys.modules, "pygls", None)  # importing it now fails
    monkeypatch.delitem(sys.modules, "kprlang.lsp", raising=False)
    assert main(["lsp"]) == 2
    assert "install `kprlang[lsp]`" in capsys.readouterr().err


def test_completion_scanner_knows_every_declaration_keyword_of_the_grammar():
    """The completion scanner starts a declaration at the keywords that open one of the grammar's
    top-level items (``_item``'s alternatives): a new declaration keyword in grammars/kpr.lark must
    reach it."""
    from lark import Lark

    from kprlang.lsp import _DECLARATIONS
    from kprlang.parser import grammar_text

    lark = Lark(grammar_text(), parser="lalr")
    terminals = {t.name: t.pattern.value for t in lark.terminals}
    items = {r.expansion[0].name for r in lark.rules if r.origin.name == "_item"}
    first = {terminals[r.expansion[0].name] for r in lark.rules
             if r.origin.name in items and r.expansion and r.expansion[0].name in terminals}
    assert items and first == set(_DECLARATIONS)


# ---- a client's bugs: every request answered, a broken frame skipped, no traceback in any message --------


def _no_traceback(client: Client) -> None:
    """No message from the server carries a Python traceback (pygls puts one in an error's ``data``)."""
    for who, message in client.transcript:
        text = json.dumps(message)
        assert who == "client" or ("traceback" not in text.lower() and 'File \\"' not in text), message


def _session() -> tuple[Server, Client]:
    """A server of its own, initialized."""
    proc = _start()
    client = Client(proc.stdout, proc.stdin)
    client.initialize()
    return proc, client


def _close(proc: Server, client: Client) -> str:
    """Shut the server down as LSP says (shutdown, exit: status 0); what it wrote on stderr."""
    try:
        assert client.request("shutdown", None) is None
        client.notify("exit", None)
        assert proc.wait(timeout=TIMEOUT) == 0, proc.log()
    finally:
        proc.kill()
        proc.wait()
    return proc.log()


def _probes(uri: str) -> dict[str, dict]:
    """Valid params of the requests an editor sends about a document, every one pygls knows (some this
    server does not offer)."""
    doc = {"textDocument": {"uri": uri}}
    at = {**doc, "position": {"line": 1, "character": 5}}
    return {
        "textDocument/hover": at,
        "textDocument/definition": at,
        "textDocument/references": {**at, "context": {"includeDeclaration": True}},
        "textDocument/rename": {**at, "newName": "TX"},
        "textDocument/completion": at,
        "textDocument/documentSymbol": doc,
        "textDocument/formatting": {**doc, "options": {"tabSize": 4, "insertSpaces": True}},
        "textDocument/codeAction": {**doc, "context": {"diagnostics": []},
                                    "range": {"start": {"line": 1, "character": 0}, "end": {"line": 1, "character": 4}}},
        "textDocument/semanticTokens/full": doc,
    }


def _negative(params: dict) -> dict | None:
    """``params`` with its first line number negative (None where it has none)."""
    text = json.dumps(params)
    return json.loads(text.replace('"line": 1', '"line": -1', 1)) if '"line": 1' in text else None


def test_every_request_gets_a_reply_malformed_params_an_invalid_params_error(server):
    """Negative positions, a ``textDocument`` that is no object, no params at all, params that are a list:
    each request gets an error response (InvalidParams, naming what is wrong); valid ones a result, or
    MethodNotFound for what the server does not offer; the server goes on."""
    uri = _uri("probed.kpr")
    server.open(uri, TEXT)
    sent: dict[int, tuple[str, str]] = {}  # id: the method, what is wrong
    for method, params in _probes(uri).items():
        bad = {"valid": params, "negative line": _negative(params), "textDocument 5": {**params, "textDocument": 5},
               "no params": None, "params a list": []}
        for what, value in bad.items():
            if what == "valid" or value is not None or what == "no params":
                sent[server.send_request(method, value)] = (method, what)
    replies: dict[int, dict] = {}
    deadline = time.monotonic() + TIMEOUT
    while len(replies) < len(sent) and time.monotonic() < deadline:
        try:
            message = server.incoming.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            break
        server.transcript.append(("server", message))
        if message.get("id") in sent and "method" not in message:
            replies[message["id"]] = message
    silent = sorted(sent[i] for i in sent if i not in replies)
    assert silent == [], f"{len(silent)} of {len(sent)} requests got no reply: {silent}"
    offered = {"textDocument/hover", "textDocument/definition", "textDocument/completion",
               "textDocument/documentSymbol", "textDocument/formatting"}
    for ident, (method, what) in sent.items():
        reply = replies[ident]
        if what == "valid":
            assert ("result" in reply) == (method in offered), reply
            assert method in offered or reply["error"]["code"] == -32601, reply
        else:
            assert reply["error"]["code"] == -32602, (method, what, reply)
            named = {"negative line": "line", "textDocument 5": "textDocument", "no params": "params",
                     "params a list": "params"}[what]
            assert named in reply["error"]["message"], (method, what, reply)
    assert server.at("textDocument/hover", uri, *_at(TEXT, "TM -> T1", 6))["contents"]["value"].startswith("**task T1")
    _no_traceback(server)


def test_requests_before_initialize_and_after_shutdown_get_an_error():
    proc = _start()
    client = Client(proc.stdout, proc.stdin)
    try:
        early = client.response(client.send_request("textDocument/documentSymbol", {"textDocument": {"uri": _uri("a.kpr")}}))
        assert early["error"]["code"] == -32002  # ServerNotInitialized
        client.initialize()
        assert client.request("shutdown", None) is None
        late = client.response(client.send_request("textDocument/documentSymbol", {"textDocument": {"uri": _uri("a.kpr")}}))
        assert late["error"]["code"] == -32600  # InvalidRequest: shut down
        client.notify("exit", None)
        assert proc.wait(timeout=TIMEOUT) == 0
    finally:
        proc.kill()
        proc.wait()
    _no_traceback(client)


_REQUEST = frame({"jsonrpc": "2.0", "id": 99, "method": "textDocument/hover",
                  "params": {"textDocument": {"uri": _uri("lost.kpr")}, "position": {"line": 0, "character": 0}}})
_BODY = _REQUEST.split(b"\r\n\r\n", 1)[1]

BROKEN = {
    "Content-Length not a number": b"Content-Length: abc\r\n\r\n" + _BODY,
    "no Content-Length": b"Content-Type: application/vscode-jsonrpc; charset=utf-8\r\n\r\n" + _BODY,
    "body shorter than its length": b"Content-Length: %d\r\n\r\n" % len(_BODY) + _BODY[:len(_BODY) // 2],
    "length over the maximum": b"Content-Length: 100000000000\r\n\r\n" + _BODY,
    "header line without end": b"Content-Type: " + b"x" * 200_000,
    "body not JSON": b"Content-Length: 9\r\n\r\n{not json",
    "body not an object": b"Content-Length: 2\r\n\r\n[]",
}


@pytest.mark.slow
@pytest.mark.parametrize("what", BROKEN)
def test_a_broken_message_gets_an_error_and_the_server_goes_on(what):
    """The server answers a message it cannot read with an error response of id null (it cannot tell the
    request's id), says on stderr what was wrong, and reads on from the next header: the next request is
    answered, shutdown and exit work."""
    proc, client = _session()
    uri = _uri("after.kpr")
    client.notify("textDocument/didOpen", {"textDocument": {"uri": uri, "languageId": "kpr", "version": 1, "text": TEXT}})
    client.send_raw(BROKEN[what] + frame({"jsonrpc": "2.0", "id": 100, "method": "textDocument/documentSymbol",
                                          "params": {"textDocument": {"uri": uri}}}))
    error = client.response(None)["error"]
    assert error["code"] in (-32700, -32600), error  # ParseError, InvalidRequest
    assert [s["name"] for s in client.response(100)["result"]][:2] == ["goalgrid", "TM"]
    err = _close(proc, client)
    assert "kprc lsp:" in err and "Traceback" not in err, err
    _no_traceback(client)


def test_the_input_ending_inside_a_message_ends_the_server_with_a_message():
    proc, client = _session()
    try:
        client.send_raw(b"Content-Length: 50\r\n\r\n{")
        proc.stdin.close()
        proc.wait(timeout=TIMEOUT)
    finally:
        proc.kill()
        proc.wait()
    err = proc.log()
    assert proc.returncode == 1 and "ended inside a message" in err and "Traceback" not in err, err


def test_a_change_before_the_open_opens_the_document():
    """A client that sends didChange first: the change is the document's text (its diagnostics published,
    hover answered); a request about a document neither open nor on disk gets an error, and no traceback
    goes to the client or the log."""
    proc, client = _session()
    uri = _uri("changed-first.kpr")
    text = TEXT.replace("!T2", "!T2 & T9")
    (d,) = client.change(uri, text, 3)
    assert d["message"] == "undefined task 'T9'"
    hover = client.at("textDocument/hover", uri, *_at(text, "TM -> T1", 6))
    assert hover["contents"]["value"].startswith("**task T1**")
    ident = client.send_request("textDocument/hover", {"textDocument": {"uri": _uri("nowhere.kpr")},
                                                       "position": {"line": 0, "character": 0}})
    error = client.response(ident)["error"]
    assert error["code"] == -32602 and "nowhere.kpr" in error["message"] and "data" not in error, error
    err = _close(proc, client)
    assert "changed-first.kpr: changed but never opened" in err and "Traceback" not in err, err
    _no_traceback(client)


def test_a_burst_of_changes_is_checked_at_its_end(server):
    """1,000 changes sent at once: the diagnostics are published a few times, not 1,000, the last for the
    last version and its text; a request right after a change sees that change's text."""
    uri = _uri("burst.kpr")
    server.open(uri, TEXT)
    texts = [TEXT.replace("!T2", f"!T2 & T{i}") for i in range(3, 1003)]  # each an undefined task of its own
    server.send_raw(b"".join(
        frame({"jsonrpc": "2.0", "method": "textDocument/didChange",
               "params": {"textDocument": {"uri": uri, "version": version}, "contentChanges": [{"text": t}]}})
        for version, t in enumerate(texts, 2)))
    published = []
    while not published or published[-1]["version"] != len(texts) + 1:
        published.append(server.receive(lambda m: m.get("method") == "textDocument/publishDiagnostics"
                                        and m["params"]["uri"] == uri)["params"])
    assert len(published) <= len(texts) // 10, f"{len(published)} publishes for {len(texts)} changes"
    assert [d["message"].split("\n")[0] for d in published[-1]["diagnostics"]] == ["undefined task 'T1002'"]
    renamed = TEXT.replace("find the orange object", "the text of the last change")
    server.notify("textDocument/didChange", {"textDocument": {"uri": uri, "version": len(texts) + 2},
                                             "contentChanges": [{"text": renamed}]})
    hover = server.at("textDocument/hover", uri, *_at(renamed, "TM -> T1", 6))
    assert hover["contents"]["value"].startswith("**task T1**: the text of the last change")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 300), min_size=1, max_size=20))
def test_frames_read_the_same_messages_however_the_bytes_arrive(sizes):
    """`kprlang.lsp.Frames` over a stream of good messages between broken ones, cut into chunks of any
    sizes: the good messages, in order, and one error for each broken one."""
    from pygls.exceptions import JsonRpcParseError

    from kprlang.lsp import Frames

    good = [{"jsonrpc": "2.0", "id": i, "method": "m", "params": {"text": "x" * 10 * i}} for i in range(5)]
    broken = [BROKEN["Content-Length not a number"], BROKEN["body shorter than its length"],
              b"Content-Type: " + b"x" * 5000, BROKEN["length over the maximum"], BROKEN["body not JSON"]]
    stream = b"".join(frame(m) + b for m, b in zip(good, broken)) + frame(good[0])
    chunks, at = [], 0
    while at < len(stream):
        size = sizes[len(chunks) % len(sizes)]
        chunks.append(stream[at:at + size])
        at += size

    async def read() -> bytes:
        return chunks.pop(0) if chunks else b""

    async def everything() -> list:
        frames, out = Frames(read), []
        while True:
            try:
                message = await frames.next()
            except JsonRpcParseError as e:
                out.append(("error", e.message))
                continue
            if message is None:
                return out
            out.append(("message", message))

    out = asyncio.run(everything())
    assert [m for kind, m in out if kind == "message"] == [*good, good[0]]
    assert [kind for kind, _ in out].count("error") == len(broken)


def test_a_finished_runs_formula_diagnostics_on_the_file_it_ran(tmp_path):
    """``kprc lsp --run DIR``: the run's W30x join the compiler's on the file it ran, follow the edits
    (a formula changed since the run: no longer reported), and a rerun's results are read again."""
    golden = ROOT / "tests" / "golden"
    shutil.copytree(golden / "W302.run", tmp_path / "W302.run")
    source = (golden / "W302.kpr").read_text()
    (tmp_path / "W302.kpr").write_text(source)
    proc = _start("--run", str(tmp_path / "W302.run"))
    client = Client(proc.stdout, proc.stdin)
    try:
        client.initialize(related=False)
        uri = (tmp_path / "W302.kpr").as_uri()
        (d,) = client.open(uri, source)
        assert d["code"] == "W302" and d["range"] == _range(_at(source, "r3: TM"), 17)
        assert client.change(uri, source.replace("T2 | T3", "T2"), 2) == []
        figures = json.loads((tmp_path / "W302.run" / "results.json").read_text())
        figures["formulas"][0]["formulas"][2]["agreement"] = 0.1  # a rerun: r3 now disagrees too
        (tmp_path / "W302.run" / "results.json").write_text(json.dumps(figures))
        assert sorted(d["code"] for d in client.change(uri, source, 3)) == ["W301", "W302"]
    finally:
        _close(proc, client)


def test_lsp_run_of_no_run_exits_2_naming_it(tmp_path):
    done = subprocess.run([sys.executable, "-m", "kprlang.cli", "lsp", "--run", str(tmp_path)], capture_output=True,
                          text=True, timeout=TIMEOUT, cwd=ROOT, check=False)
    assert done.returncode == 2 and done.stderr.startswith(f"kprc lsp: --run {tmp_path}: ")
