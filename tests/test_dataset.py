"""Offline datasets: collection, the HDF5 round trip, validation, and the ``hodt collect`` command."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
import torch

from hodt.baselines.policy import act
from hodt.cli import main
from hodt.config import load as load_config
from hodt.data.dataset import ARRAYS, SCHEMA_VERSION, collect, load, save
from hodt.errors import UserError
from hodt.scenarios import SCENARIOS

SLOTS, EPISODES, SEED = 24, 2, 3
CASES = [("power", "itlinq"), ("power", "random_power"), ("beam", "random"), ("beam", "max_gain")]


def tiny_config():
    return load_config("quick", {"power.rings": 1, "power.traffic.slots": SLOTS, "beam.traffic.slots": SLOTS})


@pytest.fixture(scope="module", params=CASES, ids=[f"{s}-{p}" for s, p in CASES])
def recorded(request):
    scenario, policy = request.param
    config = tiny_config()
    return config, scenario, policy, collect(config, SCENARIOS[scenario], policy, EPISODES, SEED, "cpu")


@pytest.fixture(scope="module")
def power_file(tmp_path_factory):
    config = tiny_config()
    dataset = collect(config, SCENARIOS["power"], "itlinq", EPISODES, SEED, "cpu")
    path = tmp_path_factory.mktemp("data") / "power.h5"
    save(dataset, path)
    return path


def copy_of(path, tmp_path, name="copy.h5"):
    target = tmp_path / name
    target.write_bytes(path.read_bytes())
    return target


def assert_one_line_user_error(path, needle, **kwargs):
    with pytest.raises(UserError) as info:
        load(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and message
    assert needle in message, message
    return message


# --- collection ---------------------------------------------------------------------------------------


def test_shapes_and_dtypes(recorded):
    config, scenario, policy, d = recorded
    K = config.power.num_links if scenario == "power" else config.beam.aps
    N = config.power.max_neighbors if scenario == "power" else d.neighbors.shape[-2]
    assert d.shape == (EPISODES, SLOTS, K)
    assert d.own.shape[:3] == (EPISODES, SLOTS, K) and d.own.shape[-1] == len(d.own_features)
    assert d.neighbors.shape == (EPISODES, SLOTS, K, N, len(d.shared_features))
    assert d.neighbor_mask.shape == d.neighbor_index.shape == (EPISODES, K, N)
    assert d.own.dtype == d.neighbors.dtype == np.float32
    assert d.actions.dtype == np.int16 and d.neighbor_index.dtype == np.int16
    assert d.rewards.dtype == d.returns_to_go.dtype == d.episode_returns.dtype == np.float64
    assert d.neighbor_mask.dtype == np.bool_
    assert np.array_equal(d.neighbor_mask, d.neighbor_index >= 0)
    assert d.actions.min() >= 0 and d.actions.max() < d.num_actions
    assert (d.rewards <= 0).all()
    assert np.array_equal(d.episodes, np.arange(EPISODES))
    assert (d.scenario, d.policy, d.seed) == (scenario, policy, SEED)
    assert d.scenario_config == dataclasses.asdict(getattr(config, scenario))
    # padded neighbor slots hold zeros
    padded = ~np.broadcast_to(d.neighbor_mask[:, None], d.neighbors.shape[:-1])
    assert (d.neighbors[padded] == 0).all()


def test_returns_to_go_and_episode_returns(recorded):
    _, _, _, d = recorded
    T = d.shape[1]
    for t in (0, 1, T // 2, T - 1):
        np.testing.assert_allclose(d.returns_to_go[:, t], d.rewards[:, t:].sum(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(d.returns_to_go[:, -1], d.rewards[:, -1])
    np.testing.assert_array_equal(d.episode_returns, d.returns_to_go[:, 0])
    assert (np.diff(d.returns_to_go, axis=1) >= 0).all()  # rewards are <= 0: the tail only shrinks
    top = np.sort(d.episode_returns.mean(axis=1))  # one return per episode: the mean over agents
    assert d.top_quartile_return() == pytest.approx(top[int(np.floor(0.75 * top.size)):].mean())
    assert d.top_quartile_return() >= d.episode_returns.mean()


def test_recording_equals_a_direct_rollout(recorded):
    config, scenario, policy_name, d = recorded
    spec = SCENARIOS[scenario]
    env = spec.make_env(config, "dataset", SEED, range(EPISODES), "cpu")
    policy = spec.make_policy(policy_name, env, config, SEED)
    observation = env.reset()
    for t in range(SLOTS):
        np.testing.assert_array_equal(d.own[:, t], observation.own.float().numpy())
        np.testing.assert_array_equal(d.neighbors[:, t], observation.neighbors.float().numpy())
        np.testing.assert_array_equal(d.neighbor_mask, observation.neighbor_mask.numpy())
        action = act(policy, env, observation)
        np.testing.assert_array_equal(d.actions[:, t], action.numpy())
        step = env.step(action)
        np.testing.assert_array_equal(d.rewards[:, t], step.reward.numpy())
        observation = step.observation
    assert step.done
    np.testing.assert_array_equal(d.neighbor_index, env.neighbor_index.numpy())


def test_dataset_episodes_are_not_evaluation_episodes(recorded):
    config, scenario, _, d = recorded
    spec = SCENARIOS[scenario]
    for purpose_seed in (SEED, config.evaluation.seed):
        env = spec.make_env(config, "evaluation", purpose_seed, range(EPISODES), "cpu")
        own = env.reset().own.float().numpy()
        for episode in range(EPISODES):
            assert not np.array_equal(own[episode], d.own[episode, 0])
    # and a different dataset seed is a different dataset
    other = collect(config, spec, d.policy, 1, SEED + 1, "cpu")
    assert not np.array_equal(other.own[0, 0], d.own[0, 0])


def test_collect_rejects_unknown_policy():
    with pytest.raises(UserError, match="nope"):
        collect(tiny_config(), SCENARIOS["power"], "nope", 1, 0, "cpu")


# --- the file -----------------------------------------------------------------------------------------


def test_save_load_round_trip(recorded, tmp_path):
    _, scenario, _, d = recorded
    path = tmp_path / "sub" / "d.h5"
    save(d, path)
    assert path.is_file() and not path.with_name("d.h5.tmp").exists()
    back = load(path, scenario=scenario)
    for field in dataclasses.fields(d):
        a, b = getattr(d, field.name), getattr(back, field.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, field.name
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        else:
            assert a == b, field.name
            assert type(a) is type(b), field.name
    with h5py.File(path, "r") as f:
        assert set(ARRAYS) <= set(f)
        assert f.attrs["schema_version"] == SCHEMA_VERSION and f.attrs["purpose"] == "dataset"
        assert f.attrs["slots"] == SLOTS and f.attrs["num_agents"] == d.shape[2]


def test_missing_file(tmp_path):
    assert_one_line_user_error(tmp_path / "nope.h5", "does not exist")


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "junk.h5"
    path.write_text("hello\n")
    assert_one_line_user_error(path, "not a readable")


def test_truncated_file(power_file, tmp_path):
    path = copy_of(power_file, tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert_one_line_user_error(path, str(path))


def test_flipped_byte_in_raw_array_fails_the_checksum(power_file, tmp_path):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r") as f:
        offset = f["episode_returns"].id.get_offset()  # contiguous, uncompressed
    assert offset is not None
    with open(path, "r+b") as f:
        f.seek(offset + 3)
        byte = f.read(1)
        f.seek(offset + 3)
        f.write(bytes([byte[0] ^ 0x10]))
    assert_one_line_user_error(path, "checksum")


def test_flipped_byte_in_compressed_array(power_file, tmp_path):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r") as f:
        chunk = f["own"].id.get_chunk_info(0)
    with open(path, "r+b") as f:
        f.seek(chunk.byte_offset + chunk.size // 2)
        byte = f.read(1)
        f.seek(chunk.byte_offset + chunk.size // 2)
        f.write(bytes([byte[0] ^ 0xFF]))
    assert_one_line_user_error(path, str(path))


def test_wrong_scenario(power_file):
    message = assert_one_line_user_error(power_file, "beam", scenario="beam")
    assert "power" in message
    assert load(power_file, scenario="power").scenario == "power"


def test_wrong_schema_version(power_file, tmp_path):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    assert_one_line_user_error(path, "schema version")


@pytest.mark.parametrize("name", ["rewards", "neighbor_mask", "episodes"])
def test_missing_array(power_file, tmp_path, name):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r+") as f:
        del f[name]
    assert_one_line_user_error(path, name)


def test_inconsistent_shape(power_file, tmp_path):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r+") as f:
        rewards = f["rewards"][()]
        del f["rewards"]
        f.create_dataset("rewards", data=rewards[:, :-1])
    assert_one_line_user_error(path, "rewards")


def test_edited_array_fails_the_checksum(power_file, tmp_path):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r+") as f:
        f["actions"][0, 0, 0] = (int(f["actions"][0, 0, 0]) + 1) % 7
    assert_one_line_user_error(path, "checksum")


# --- the command --------------------------------------------------------------------------------------

TINY = ["--slots", "20", "--set", "power.rings=1", "--preset", "quick"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["collect", "power", "--policy", "nope", "--episodes", "1"], "nope"),
        (["collect", "power", "--policy", "full_power", "--episodes", "0"], "episodes"),
        (["collect", "power", "--policy", "full_power", "--episodes", "-3"], "episodes"),
        (["collect", "nope", "--policy", "full_power", "--episodes", "1"], "nope"),
        (["collect", "beam", "--policy", "itlinq", "--episodes", "1"], "itlinq"),
        (["collect", "power", "--policy", "full_power", "--episodes", "1", "--dataset-seed", "-1"],
         "dataset-seed"),
        (["collect", "power", "--policy", "full_power", "--episodes", "1", "--device", "tpu"], "tpu"),
        (["collect", "power", "--policy", "full_power", "--episodes", "x"], "episodes"),
    ],
)
def test_collect_mistakes_exit_2_with_one_line(args, needle, capsys, tmp_path):
    out = tmp_path / "d.h5"
    code = main([*args, "--out", str(out), *TINY])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hodt: error: ") and needle in lines[0]
    assert captured.out == ""
    assert not out.exists() and not list(tmp_path.iterdir())


def test_collect_writes_a_loadable_file(capsys, tmp_path):
    out = tmp_path / "runs" / "d.h5"
    code = main(["collect", "power", "--policy", "full_power", "--episodes", "2", "--out", str(out),
                 "--dataset-seed", "5", *TINY])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    d = load(out, scenario="power")
    assert d.shape == (2, 20, 7)
    assert d.policy == "full_power" and d.seed == 5
    assert (d.actions == d.num_actions - 1).all()
    direct = collect(load_config("quick", {"power.rings": 1, "power.traffic.slots": 20}), SCENARIOS["power"],
                     "full_power", 2, 5, "cpu")
    np.testing.assert_array_equal(d.own, direct.own)
    np.testing.assert_array_equal(d.returns_to_go, direct.returns_to_go)


@pytest.mark.parametrize("attribute,value",
                         [("policy", None), ("num_actions", None), ("own_features", "[oops")])
def test_missing_or_corrupt_attribute_is_a_user_error(power_file, tmp_path, attribute, value):
    path = copy_of(power_file, tmp_path)
    with h5py.File(path, "r+") as f:
        if value is None:
            del f.attrs[attribute]
        else:
            f.attrs[attribute] = value
    assert_one_line_user_error(path, str(path))


# --- a perturbed teacher --------------------------------------------------------------------------------

NOISE = 0.4


@pytest.fixture(scope="module")
def perturbed():
    config = tiny_config()
    return config, collect(config, SCENARIOS["power"], "itlinq", EPISODES, SEED, "cpu", action_noise=NOISE)


def test_perturbed_labels_are_the_teachers_choice_on_the_states_the_played_actions_reach(perturbed):
    config, d = perturbed
    spec = SCENARIOS["power"]
    env = spec.make_env(config, "dataset", SEED, range(EPISODES), "cpu")
    teacher = spec.make_policy("itlinq", env, config, SEED)
    observation = env.reset()
    for t in range(SLOTS):
        np.testing.assert_array_equal(d.own[:, t], observation.own.float().numpy())
        np.testing.assert_array_equal(d.labels[:, t], act(teacher, env, observation).numpy())
        step = env.step(torch.from_numpy(d.actions[:, t].astype(np.int64)))
        np.testing.assert_array_equal(d.rewards[:, t], step.reward.numpy())
        observation = step.observation
    assert d.action_noise == NOISE and d.targets is d.labels


def test_perturbation_touches_queued_slots_only_at_its_rate(perturbed):
    _, d = perturbed
    changed, queued = d.actions != d.labels, d.queued()
    assert not changed[~queued].any()
    # a uniform draw over A actions keeps the teacher's with probability 1/A
    expected = NOISE * (1 - 1 / d.num_actions)
    assert abs(changed[queued].mean() - expected) < 0.1, changed[queued].mean()
    plain = collect(tiny_config(), SCENARIOS["power"], "itlinq", EPISODES, SEED, "cpu")
    assert plain.labels is None and plain.targets is plain.actions and plain.action_noise == 0.0
    np.testing.assert_array_equal(d.labels[:, 0], plain.actions[:, 0])  # same state, same choice
    assert not np.array_equal(d.own, plain.own)


def test_perturbed_round_trip_and_an_edited_label_fails_the_checksum(perturbed, tmp_path):
    _, d = perturbed
    path = tmp_path / "p.h5"
    save(d, path)
    back = load(path, scenario="power")
    np.testing.assert_array_equal(back.labels, d.labels)
    assert back.action_noise == NOISE and back.checksum == d.checksum
    with h5py.File(path, "r+") as f:
        f["labels"][0, 0, 0] = (f["labels"][0, 0, 0] + 1) % d.num_actions
    assert_one_line_user_error(path, "checksum")


def test_an_unperturbed_file_has_no_labels(power_file):
    with h5py.File(power_file, "r") as f:
        assert "labels" not in f and "action_noise" not in f.attrs
    assert load(power_file).labels is None


def test_collect_rejects_action_noise_out_of_range(capsys, tmp_path):
    out = tmp_path / "d.h5"
    code = main(["collect", "power", "--policy", "itlinq", "--episodes", "1", "--out", str(out),
                 "--action-noise", "1.5", *TINY])
    captured = capsys.readouterr()
    assert code == 2 and len(captured.err.splitlines()) == 1 and "action noise" in captured.err
    assert not list(tmp_path.iterdir())
