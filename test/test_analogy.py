"""The analogy-making regularizer (Eq. 1-6): sampler validity and the value of each term on hand-built embeddings."""
import numpy as np
import pytest
import torch

from hcrl_ros.agents import AnalogyConfig, AnalogyRegularizer, SubtaskController, analogy_mask, is_analogy
from hcrl_ros.world.objects import NUM_OBJECTS, NUM_VERBS
from hcrl_ros.world.tasks import ALL_SUBTASKS, SEEN_SUBTASKS

torch.set_num_threads(1)
TAU = 3.0


def _additive(scale=10.0, seed=0):
    """phi(v, o) = V[v] + O[o]: an exact analogy structure; large random V, O so distinct subtasks are far apart."""
    g = torch.Generator().manual_seed(seed)
    V, O = scale * torch.randn(NUM_VERBS, 32, generator=g), scale * torch.randn(NUM_OBJECTS, 32, generator=g)
    return lambda verb, obj: V[verb] + O[obj]


def test_is_analogy_definition():
    v1o1, v1o2, v2o1, v2o2 = (0, 1), (0, 2), (1, 1), (1, 2)
    assert is_analogy(v1o1, v1o2, v2o1, v2o2)          # [v1,o1]:[v1,o2] :: [v2,o1]:[v2,o2]
    assert is_analogy(v1o1, v2o1, v1o2, v2o2)          # [v1,o1]:[v2,o1] :: [v1,o2]:[v2,o2]
    assert not is_analogy(v1o1, v1o2, v2o2, v2o1)      # object change reversed
    assert not is_analogy(v1o1, v1o2, v2o1, (1, 3))    # different target object
    assert not is_analogy(v1o1, v2o2, v1o2, v2o1)      # both arguments change, inconsistently
    quads = np.array([[v1o1, v1o2, v2o1, v2o2], [v1o1, v1o2, v2o2, v2o1]])
    assert analogy_mask(quads).tolist() == [True, False]


def test_sampler_emits_only_valid_quadruples_and_pairs():
    reg = AnalogyRegularizer(AnalogyConfig(sim_samples=500, dis_samples=500, diff_samples=500))
    s = reg.sample(np.random.default_rng(0))
    args = reg.subtasks
    sim, dis = args[s.sim], args[s.dis]                 # [N, 4, 2]
    assert len(sim) == len(dis) == len(s.diff) == 500
    assert analogy_mask(sim).all() and not analogy_mask(dis).any()
    for a, b, c, d in sim:                              # every G_sim quadruple is a non-trivial parallelogram
        assert len({a[0], b[0], c[0], d[0]}) == 2 and len({a[1], b[1], c[1], d[1]}) == 2
        assert len({tuple(x) for x in (a, b, c, d)}) == 4
        assert (a[0] == b[0] and c[0] == d[0] and a[1] == c[1] and b[1] == d[1]) or \
               (a[1] == b[1] and c[1] == d[1] and a[0] == c[0] and b[0] == d[0])
    assert (s.diff[:, 0] != s.diff[:, 1]).all()
    # both forms of parallelogram are drawn
    same_verb_first = (sim[:, 0, 0] == sim[:, 1, 0])
    assert same_verb_first.any() and (~same_verb_first).any()
    # the universe is all 45 subtasks, unseen included (arguments only, never experience)
    assert len(reg.subtasks) == len(ALL_SUBTASKS) == 45
    assert len(reg.sim_table) == 2 * (3 * 2) * (15 * 14)


def test_sampler_on_a_restricted_universe_stays_inside_it():
    reg = AnalogyRegularizer(AnalogyConfig(sim_samples=200, dis_samples=200, diff_samples=200), subtasks=SEEN_SUBTASKS)
    s = reg.sample(1)
    assert s.sim.max() < len(SEEN_SUBTASKS) and s.dis.max() < len(SEEN_SUBTASKS)
    assert analogy_mask(reg.subtasks[s.sim]).all()


def test_exact_analogy_embedding_has_zero_sim_and_no_penalties():
    reg = AnalogyRegularizer(AnalogyConfig(xi=0.5))
    total, terms = reg.loss(_additive(), rng=0)
    assert terms["sim"].item() == pytest.approx(0.0, abs=1e-6)
    assert terms["dis"].item() == pytest.approx(0.0, abs=1e-6)   # non-analogies are far apart
    assert terms["diff"].item() == pytest.approx(0.0, abs=1e-6)
    assert total.item() == pytest.approx(0.0, abs=1e-6)


def test_collapsed_embedding_pays_tau_squared():
    reg = AnalogyRegularizer(AnalogyConfig(rho1=1.0, rho2=2.0, xi=0.1))
    const = torch.ones(7, requires_grad=True)
    total, terms = reg.loss(lambda v, o: const.expand(len(v), 7), rng=0)
    assert terms["diff"].item() == pytest.approx(TAU ** 2, abs=1e-4)   # every distinct pair: (tau - 0)^2
    assert terms["dis"].item() == pytest.approx(TAU ** 2, abs=1e-4)
    assert terms["sim"].item() == 0.0
    assert terms["am"].item() == pytest.approx(TAU ** 2 * (1 + 2), abs=1e-3)
    assert total.item() == pytest.approx(0.1 * terms["am"].item(), rel=1e-6)
    total.backward()
    assert torch.isfinite(const.grad).all()   # no NaN from the norm's gradient at 0


def test_non_analogies_closer_than_tau_are_penalised_and_far_ones_are_not():
    reg = AnalogyRegularizer()
    # additive but tiny: every non-analogy residual is well under tau, so L_dis ~ tau^2 while L_sim = 0
    _, small = reg.loss(_additive(scale=0.01), rng=0)
    assert small["sim"].item() == pytest.approx(0.0, abs=1e-8)
    assert small["dis"].item() > 0.9 * TAU ** 2
    _, large = reg.loss(_additive(scale=10.0), rng=0)
    assert large["dis"].item() == pytest.approx(0.0, abs=1e-6)
    # hand-check one near-miss: the residual norm 1 < tau gives (tau - 1)^2
    emb = torch.zeros(len(reg.subtasks), 4)
    a, b, c, d = 0, 1, 2, 3
    emb[d, 0] = 1.0
    samples = reg.sample(0)._replace(sim=np.zeros((0, 4), np.int64), dis=np.array([[a, b, c, d]]),
                                     diff=np.zeros((0, 2), np.int64))
    _, terms = reg.loss_from_embeddings(emb, samples)
    assert terms["dis"].item() == pytest.approx((TAU - 1.0) ** 2, abs=1e-4)


def test_sim_term_matches_eq4_by_hand():
    reg = AnalogyRegularizer()
    emb = torch.randn(len(reg.subtasks), 5, generator=torch.Generator().manual_seed(3))
    s = reg.sample(0)
    _, terms = reg.loss_from_embeddings(emb, s)
    q = torch.as_tensor(s.sim)
    ref = (emb[q[:, 0]] - emb[q[:, 1]] - emb[q[:, 2]] + emb[q[:, 3]]).pow(2).sum(-1).mean()
    assert terms["sim"].item() == pytest.approx(ref.item(), rel=1e-5)


def test_regularizer_trains_a_controller_embedding_towards_analogies():
    torch.manual_seed(0)
    model = SubtaskController()
    reg = AnalogyRegularizer(AnalogyConfig(xi=1.0))
    opt = torch.optim.Adam([model.verb_embedding, model.object_embedding], lr=0.05)
    first = None
    for step in range(60):
        total, terms = reg.loss(model.embed, rng=step)
        first = first if first is not None else terms["am"].item()
        opt.zero_grad()
        total.backward()
        opt.step()
    assert terms["am"].item() < 0.1 * first
    # only the embedding's parameters are touched by the regularizer
    assert model.conv3.weight.grad is None


def test_rng_forms_are_reproducible():
    reg = AnalogyRegularizer()
    a = reg.sample(np.random.default_rng(5))
    b = reg.sample(np.random.default_rng(5))
    c = reg.sample(torch.Generator().manual_seed(5))
    d = reg.sample(torch.Generator().manual_seed(5))
    assert all((x == y).all() for x, y in zip(a, b))
    assert all((x == y).all() for x, y in zip(c, d))


def test_allow_filter_restricts_asserted_analogies():
    group = {o: o % 2 for o in range(NUM_OBJECTS)}
    reg = AnalogyRegularizer(allow=lambda v1, v2, o1, o2: group[o1] == group[o2])
    objs = reg.subtasks[reg.sim_table][:, :, 1]        # [N, 4]
    assert all(len({group[int(o)] for o in row}) == 1 for row in objs)
