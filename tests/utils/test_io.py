import json
import os

import pytest

from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_path, atomic_write_json, read_json, read_jsonl


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("killed")
    assert not target.exists()
    assert os.listdir(tmp_path) == []
    atomic_write_json(target, {"a": 1})
    assert read_json(target) == {"a": 1}


def test_read_jsonl_names_the_bad_line(tmp_path):
    p = tmp_path / "ann.jsonl"
    p.write_text(json.dumps({"a": 1}) + "\n{not json\n")
    with pytest.raises(UserError, match=r"ann.jsonl:2: malformed JSON line"):
        read_jsonl(p)
    p.write_text("[1, 2]\n")
    with pytest.raises(UserError, match=r":1: line is not a JSON object"):
        read_jsonl(p)
    with pytest.raises(UserError, match="file is missing"):
        read_jsonl(tmp_path / "none.jsonl")
