"""Training records: loading and its errors, per-epoch order, sharding by rank, resumable position."""

from __future__ import annotations

import json

import pytest
from student_fixtures import write_dataset

from student_worker.data import DataError, ShardedBatches, load_records, require_references


def _record(text="hi", answer="ok", images=()):
    content = [{"type": "image"} for _ in images] + [{"type": "text", "text": text}]
    return {"messages": [{"role": "user", "content": content}, {"role": "assistant", "content": answer}], "images": list(images)}


def test_load_file_reference_and_images(tmp_path):
    path = write_dataset(tmp_path / "d", n=3)
    records = load_records(path)
    assert [r.index for r in records] == [0, 1, 2]
    r = records[0]
    assert r.reference == "Move left."
    assert [m["role"] for m in r.prompt] == ["user"]  # the reference turn is not in the prompt
    assert r.images[0].is_absolute() and r.images[0].is_file()
    assert r.images[0].parent == (tmp_path / "d" / "images").resolve()  # relative to the JSONL file
    assert r.source.endswith("train.jsonl:1")


def test_load_folder_in_sorted_order_with_string_content(tmp_path):
    (tmp_path / "b.jsonl").write_text(json.dumps(_record("second")) + "\n\n")  # blank lines are skipped
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "c.jsonl").write_text(json.dumps(_record("third")) + "\n")
    (tmp_path / "a.jsonl").write_text(json.dumps(_record("first")) + "\n")
    records = load_records(tmp_path)
    assert [r.prompt[0]["content"][0]["text"] for r in records] == ["first", "second", "third"]
    assert records[0].reference == "ok"
    assert records[0].prompt[0]["content"] == [{"type": "text", "text": "first"}]


@pytest.mark.parametrize(
    "record, message",
    [
        ({"messages": [{"role": "user", "content": "q"}, {"role": "system", "content": "s"}]}, "last message must be the assistant"),
        ({"messages": [{"role": "assistant", "content": "a"}]}, "prompt turn must come before"),
        (_record(images=["missing.png"]), "not found"),
        ({**_record(), "images": ["x.png"]}, "0 image parts in the messages but 1 paths"),
        ({"messages": [{"role": "robot", "content": "q"}, {"role": "assistant", "content": "a"}]}, "role must be"),
        ({"messages": [{"role": "user", "content": [{"type": "video"}]}, {"role": "assistant", "content": "a"}]}, "content parts are"),
        (_record(answer=""), "reference answer is empty"),
        ({"text": "no messages"}, "non-empty 'messages'"),
    ],
)
def test_bad_records_name_file_and_line(tmp_path, record, message):
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps(_record()) + "\n" + json.dumps(record) + "\n")
    with pytest.raises(DataError, match=message) as err:
        load_records(path)
    assert f"{path}:2" in str(err.value)


def test_not_json_and_missing_paths(tmp_path):
    (tmp_path / "x.jsonl").write_text("{not json\n")
    with pytest.raises(DataError, match=r"x.jsonl:1: not valid JSON"):
        load_records(tmp_path / "x.jsonl")
    with pytest.raises(DataError, match="no such file or folder"):
        load_records(tmp_path / "nope.jsonl")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no \\*.jsonl files"):
        load_records(tmp_path / "empty")


def test_each_epoch_is_a_seeded_permutation():
    s = ShardedBatches(n_records=10, batch_size=3, seed=7)
    assert s.batches_per_epoch == 3  # the last incomplete batch is dropped
    epoch0 = [s.next() for _ in range(3)]
    epoch1 = [s.next() for _ in range(3)]
    assert {e for e, _ in epoch0} == {0} and {e for e, _ in epoch1} == {1}
    seen0 = [i for _, b in epoch0 for i in b]
    assert len(set(seen0)) == 9  # no repeats within an epoch
    assert seen0 != [i for _, b in epoch1 for i in b]  # reshuffled
    again = ShardedBatches(n_records=10, batch_size=3, seed=7)
    assert [again.next() for _ in range(6)] == epoch0 + epoch1  # deterministic
    other = ShardedBatches(n_records=10, batch_size=3, seed=8)
    assert [other.next() for _ in range(3)] != epoch0


def test_ranks_split_the_global_batch_of_one_process():
    one = ShardedBatches(n_records=13, batch_size=4, world_size=1, rank=0, seed=3)
    ranks = [ShardedBatches(n_records=13, batch_size=2, world_size=2, rank=r, seed=3) for r in range(2)]
    assert one.batches_per_epoch == ranks[0].batches_per_epoch == 3
    for _ in range(7):  # across an epoch boundary
        epoch, full = one.next()
        parts = [s.next() for s in ranks]
        assert all(e == epoch for e, _ in parts)
        assert parts[0][1] + parts[1][1] == full  # rank 0 takes the first half, rank 1 the second
        assert not set(parts[0][1]) & set(parts[1][1])


@pytest.mark.parametrize("world,rank", [(1, 0), (2, 1)])
def test_peek_is_what_next_returns_next_and_does_not_advance(world, rank):
    """The trainer renders `peek`'s batch ahead: it must be the batch `next` then gives, across an
    epoch's end, and leave the stream where it was."""
    s = ShardedBatches(n_records=10, batch_size=2, world_size=world, rank=rank, seed=5)
    twin = ShardedBatches(n_records=10, batch_size=2, world_size=world, rank=rank, seed=5)
    for _ in range(3 * s.batches_per_epoch + 1):
        ahead = s.peek()
        assert s.peek() == ahead and s.position == twin.position  # nothing moved
        epoch, indices = s.next()
        assert indices == ahead and (epoch, indices) == twin.next()


def test_position_resumes_the_same_stream():
    s = ShardedBatches(n_records=9, batch_size=2, seed=1)
    for _ in range(5):
        s.next()
    state = s.state_dict()
    assert state == {"epoch": 1, "batch": 1}
    expected = [s.next() for _ in range(6)]
    resumed = ShardedBatches(n_records=9, batch_size=2, seed=1)
    resumed.load_state_dict(json.loads(json.dumps(state)))  # as stored in trainer_state.json
    assert [resumed.next() for _ in range(6)] == expected


def test_too_few_records_for_a_global_batch():
    with pytest.raises(DataError, match="fewer than one global batch"):
        ShardedBatches(n_records=3, batch_size=2, world_size=2)


def test_unlabelled_prompts_load_and_sft_refuses_them(tmp_path):
    path = tmp_path / "mixed.jsonl"
    prompt = {"messages": [{"role": "user", "content": "where to?"}]}
    path.write_text(json.dumps(_record()) + "\n" + json.dumps(prompt) + "\n")
    labelled, unlabelled = load_records(path)
    assert labelled.reference == "ok" and unlabelled.reference is None
    assert unlabelled.prompt == [{"role": "user", "content": [{"type": "text", "text": "where to?"}]}]
    require_references([labelled], "sft needs answers")  # no error
    with pytest.raises(DataError, match=r"mixed.jsonl:2: no reference answer .*but sft needs answers; 1 of 2"):
        require_references([labelled, unlabelled], "sft needs answers")
