import json

import numpy as np
import pytest

from lvmarl.config import engine as config
from lvmarl.theory import algorithm1, games, prop1
from lvmarl.theory.commands import (
    DEFAULT_BETA,
    PROP1_MAX_AGENTS,
    ConvergeConfig,
    Prop1Config,
    run_converge,
    run_prop1,
)


def bandit(table):
    return games.TabularGame(
        "bandit",
        np.asarray(table, float)[None],
        np.ones((1,) + np.shape(table) + (1,)),
        np.ones(1),
        0.0,
    ).checked()


def chain():
    """State 0 moves to the absorbing state 1 (reward 1 per step) only if both agents play 1."""
    transition = np.zeros((2, 2, 2, 2))
    transition[0, :, :, 0] = 1.0
    transition[0, 1, 1] = [0.0, 1.0]
    transition[1, :, :, 1] = 1.0
    reward = np.zeros((2, 2, 2))
    reward[1] = 1.0
    return games.TabularGame("chain", reward, transition, np.array([1.0, 0.0]), 0.5).checked()


def test_two_agent_bandit_by_hand():
    game = bandit([[1.0, 0.0], [0.0, 2.0]])
    pi = np.array([[[0.25, 0.75]], [[0.5, 0.5]]])
    ev = games.evaluate(game, pi)
    assert ev.j == pytest.approx(0.25 * 0.5 * 1.0 + 0.75 * 0.5 * 2.0)
    np.testing.assert_allclose(ev.q[0], [[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(ev.advantage[0], [[0.125, -0.875], [-0.875, 1.125]])
    np.testing.assert_allclose(games.marginalise(ev.q, pi, [0])[0], [0.5, 1.0])
    np.testing.assert_allclose(games.marginalise(ev.q, pi, [1])[0], [0.25, 1.5])
    np.testing.assert_allclose(games.marginalise(ev.q, pi, [1, 0])[0], ev.q[0].T)
    # Best responses: agent 0 gets max(0.5, 1.0), agent 1 max(0.25, 1.5).
    np.testing.assert_allclose(games.nash_gaps(game, pi), [1.0 - 0.875, 1.5 - 0.875])
    assert games.nash_gap(game, pi) == pytest.approx(0.625)


def test_discounted_values_by_hand():
    game = chain()
    ev = games.evaluate(game, games.uniform_policy(game))
    # V1 = 1 / (1 - 0.5); V0 = 0.5 (V1 / 4 + 3 V0 / 4).
    np.testing.assert_allclose(ev.v, [0.4, 2.0])
    np.testing.assert_allclose(ev.q[0], [[0.2, 0.2], [0.2, 1.0]])
    assert ev.j == pytest.approx(0.4)
    both_one = games.deterministic_policy(game, [1, 1])
    np.testing.assert_allclose(games.evaluate(game, both_one).v, [1.0, 2.0])
    assert games.optimal_return(game) == pytest.approx(1.0)


def test_nash_gap_of_equilibria_and_non_equilibria():
    climbing = games.make_game("coordination")
    for actions in ([0, 0], [1, 1]):
        assert games.nash_gap(climbing, games.deterministic_policy(climbing, actions)) == 0.0
    # (2, 2) pays 5; the row player gains by switching to 1 (pays 6). Rewards are over 30.
    gap = games.nash_gap(climbing, games.deterministic_policy(climbing, [2, 2]))
    assert gap == pytest.approx(1.0 / 30.0)
    # (0, 1) pays -30; the column player moving to 0 reaches 11.
    gap = games.nash_gap(climbing, games.deterministic_policy(climbing, [0, 1]))
    assert gap == pytest.approx(41.0 / 30.0)

    game = chain()
    # Both stuck on 0 is a (suboptimal) equilibrium: one agent alone cannot leave state 0.
    assert games.nash_gap(game, games.deterministic_policy(game, [0, 0])) == pytest.approx(0.0)
    assert games.nash_gap(game, games.deterministic_policy(game, [1, 1])) == pytest.approx(0.0)
    # Partner plays 1 w.p. 1/2 in state 0: playing 1 gives V0 = 0.5 (V1 / 2 + V0 / 2) = 2/3.
    pi = games.deterministic_policy(game, [0, 0])
    pi[1, 0] = [0.5, 0.5]
    assert games.nash_gaps(game, pi)[0] == pytest.approx(2.0 / 3.0)


def test_game_registry():
    assert set(games.GAMES) == {"majority", "coordination", "random_common_payoff", "markov"}
    for name in games.GAMES:
        game = games.make_game(name)
        assert game.reward.shape == (game.n_states,) + (game.n_actions,) * game.n_agents
    assert games.make_game("majority", agents=4).n_agents == 4
    assert games.make_game("markov").n_states > 1
    with pytest.raises(ValueError, match="valid choices: majority"):
        games.make_game("nope")
    with pytest.raises(ValueError, match="agents"):
        games.make_game("majority", agents=5)


def test_surrogate_maximiser_is_the_argmax():
    grid = np.linspace(1e-4, 1 - 1e-4, 200_001)
    for w in (-3.0, -0.5, 0.0, 0.7, 1.0, 4.0):
        for old in (0.2, 0.5):
            p = float(prop1.surrogate_maximiser(w, old, 1.5))
            kl = old * np.log(old / grid) + (1 - old) * np.log((1 - old) / (1 - grid))
            best = grid[np.argmax(grid / old * w - 1.5 * kl)]
            assert 0.0 < p < 1.0
            assert p == pytest.approx(best, abs=1e-4)
    assert float(prop1.surrogate_maximiser(1.0, 0.5, 1.5)) == pytest.approx(0.75)
    # Far out, 1 - p ~ C old (1 - old) / w: the complement keeps it where p rounds to 1.
    p, u = prop1.surrogate_update(1e20, 0.5, 1.5)
    assert p == 1.0 and u == pytest.approx(0.375e-20, rel=1e-9)
    p, u = prop1.surrogate_update(-2.0, 0.5, 1.5)
    assert p + u == pytest.approx(1.0) and p < 0.5


def test_proposition1_bound_and_clipping():
    result = prop1.proposition1(8, C=1.5, samples=20_000, seed=0)
    m = np.arange(1, 9)
    np.testing.assert_allclose(result.bound, 1.5 ** (m - 1) / 2)
    assert (result.expected_ratio >= result.bound).all()
    assert (result.ratio[1:] >= 1.5 ** (m[1:] - 1)).all()
    assert result.updated_probability[0] == pytest.approx(0.75)
    assert (np.diff(result.updated_probability) > 0).all()
    assert result.p_event == pytest.approx(0.5 + 70 / 512)
    assert (result.weight_clipped <= 1.0).all()
    assert (result.expected_ratio_clipped <= 1.0).all()
    np.testing.assert_allclose(result.updated_probability_clipped, 0.75)
    # Clipped estimates stay within the reward range; raw ones grow with the position.
    assert (result.variance_clipped <= 1.0).all()
    assert result.variance[-1] > 10 * result.variance_clipped[-1]
    np.testing.assert_allclose(result.variance, result.variance_exact, rtol=0.15)
    np.testing.assert_allclose(result.variance_clipped, result.variance_clipped_exact, rtol=0.05)
    # With A = +-1, E[(R A)^2] = E_new[R], so Var[R A] <= E_new[R] (eq. 6 with eps = 1).
    assert (result.variance_exact <= result.expected_ratio_product + 1e-12).all()


def test_clipped_weights_never_exceed_one():
    for name in ("majority", "coordination", "markov"):
        game = games.make_game(name)
        clipped = algorithm1.run(game, 20, beta=0.05, weight="clipped")
        assert clipped.max_weight <= 1.0
        assert clipped.max_weight == pytest.approx(1.0)
    raw = algorithm1.run(games.make_game("majority"), 20, beta=0.05, weight="raw")
    assert raw.max_weight > 1.5


def test_update_rule_for_the_first_agent_is_a_softmax_of_partial_q():
    game = games.make_game("random_common_payoff")
    log_pi = np.log(games.uniform_policy(game))
    step = algorithm1.sequential_step(game, log_pi, [2, 0, 1], step_size=3.0)
    q = games.evaluate(game, np.exp(log_pi)).q
    expected = np.exp(3.0 * games.marginalise(q, np.exp(log_pi), [2]))
    expected /= expected.sum(axis=-1, keepdims=True)
    np.testing.assert_allclose(np.exp(step.log_pi[2]), expected)


@pytest.mark.parametrize("name", sorted(games.GAMES))
def test_gap_mean_decays_like_inverse_sqrt_k(name):
    result = algorithm1.convergence(
        games.make_game(name), (10, 30, 100, 300, 1000), DEFAULT_BETA[name]
    )
    assert result.fitted_slope <= -0.4
    assert (np.diff(result.nash_gap_mean) < 0).all()


def test_fitted_slope():
    assert algorithm1.fitted_slope([1, 10, 100], [1.0, 0.1, 0.01]) == pytest.approx(-1.0)
    assert algorithm1.fitted_slope([5, 5], [1.0, 2.0]) is None


def test_run_prop1_writes_files(tmp_path, capsys):
    data = run_prop1(Prop1Config(agents=4, samples=1000, out=str(tmp_path)))
    saved = json.loads((tmp_path / "prop1.json").read_text())
    keys = {"position", "expected_ratio", "expected_ratio_clipped", "bound", "variance"}
    keys |= {"variance_clipped", "updated_probability"}
    assert keys <= set(saved)
    assert len(saved["position"]) == 4
    assert saved == json.loads(json.dumps(data))
    assert (tmp_path / "prop1.png").stat().st_size > 0
    assert "bound" in capsys.readouterr().out


def test_run_converge_writes_files(tmp_path, capsys):
    cfg = ConvergeConfig(game="majority", agents=4, K=(5, 20), out=str(tmp_path))
    run_converge(cfg)
    saved = json.loads((tmp_path / "converge.json").read_text())
    keys = {"K", "nash_gap_mean", "nash_gap_last", "return", "fitted_slope", "max_weight"}
    assert keys | {"config"} <= set(saved)
    assert saved["K"] == [5, 20]
    assert saved["config"]["agents"] == 4
    assert all(w <= 1.0 for w in saved["max_weight"])
    assert (tmp_path / "converge.png").stat().st_size > 0
    assert "fitted slope" in capsys.readouterr().out


@pytest.mark.parametrize(
    "cls, changes, key",
    [
        (Prop1Config, {"agents": 7}, "agents"),
        (Prop1Config, {"agents": 0}, "agents"),
        (Prop1Config, {"agents": 8.0}, "agents"),
        (Prop1Config, {"agents": 1000}, "agents"),
        (Prop1Config, {"C": 0.0}, "C"),
        (Prop1Config, {"C": float("nan")}, "C"),
        (Prop1Config, {"samples": 1}, "samples"),
        (Prop1Config, {"seed": -1}, "seed"),
        (Prop1Config, {"advantage": "exact"}, "advantage"),
        (Prop1Config, {"out": ""}, "out"),
        (ConvergeConfig, {"game": "chess"}, "game"),
        (ConvergeConfig, {"K": ()}, "K"),
        (ConvergeConfig, {"K": (10, 0)}, "K"),
        (ConvergeConfig, {"K": (10, 2.5)}, "K"),
        (ConvergeConfig, {"beta": 0.0}, "beta"),
        (ConvergeConfig, {"beta": -1.0}, "beta"),
        (ConvergeConfig, {"beta": float("inf")}, "beta"),
        (ConvergeConfig, {"order": "reverse"}, "order"),
        (ConvergeConfig, {"weight": "soft"}, "weight"),
        (ConvergeConfig, {"seed": -3}, "seed"),
        (ConvergeConfig, {"game_seed": -1}, "game_seed"),
        (ConvergeConfig, {"game": "majority", "agents": 5}, "agents"),
        (ConvergeConfig, {"game": "majority", "agents": 64}, "agents"),
        (ConvergeConfig, {"game": "coordination", "agents": 3}, "agents"),
        (ConvergeConfig, {"game": "markov", "agents": 1}, "agents"),
        (ConvergeConfig, {"out": "  "}, "out"),
    ],
)
def test_validate_rejects(cls, changes, key):
    with pytest.raises(ValueError, match=key):
        cls(**changes).validate()


@pytest.mark.parametrize(
    "cls, key, inside, outside",
    [
        (Prop1Config, "agents", 2, 0),
        (Prop1Config, "agents", PROP1_MAX_AGENTS, PROP1_MAX_AGENTS + 2),
        (Prop1Config, "samples", 2, 1),
        (Prop1Config, "seed", 0, -1),
        (ConvergeConfig, "K", (1,), (0,)),
        (ConvergeConfig, "seed", 0, -1),
        (ConvergeConfig, "game_seed", 0, -1),
    ],
)
def test_validate_accepts_each_range_up_to_its_edge(cls, key, inside, outside):
    """The last valid value of a bounded key passes and the next one is refused, naming it."""
    cls(**{key: inside}).validate()
    with pytest.raises(ValueError, match=key):
        cls(**{key: outside}).validate()


def test_validate_accepts_defaults():
    """The defaults pass, and each game's config builds that game with the factory's own
    agent count and the per-game step constant; an explicit agents and beta are the ones used."""
    Prop1Config().validate()
    for name in games.GAMES:
        cfg = ConvergeConfig(game=name)
        cfg.validate()
        assert "agents" not in cfg.game_kwargs()
        assert cfg.resolved_beta() == DEFAULT_BETA[name]
    cfg = ConvergeConfig(game="random_common_payoff", agents=4, beta=0.2)
    cfg.validate()
    assert games.make_game(cfg.game, **cfg.game_kwargs()).n_agents == 4
    assert cfg.resolved_beta() == 0.2
    # majority: 2 actions, so at most 16 agents within MAX_JOINT_ACTIONS = 2^16 joint actions
    ConvergeConfig(game="majority", agents=16).validate()
    with pytest.raises(ValueError, match="agents"):
        ConvergeConfig(game="majority", agents=18).validate()


def test_configs_build_from_key_value_strings():
    cfg = config.build(ConvergeConfig, {"game": "markov", "K": "10,30", "beta": "0.3"})
    assert cfg.K == (10, 30) and cfg.beta == 0.3 and cfg.agents is None
    cfg = config.build(Prop1Config, {"agents": "6", "C": "2"})
    assert cfg.agents == 6 and cfg.C == 2.0
    with pytest.raises(ValueError, match="agents"):
        config.build(Prop1Config, {"agents": "5"})
