"""The meta controller's memory, pointer and update schemes (paper section 5, Algorithms 1-2, Eq. 7)."""
import pytest
import torch

from hcrl_ros.agents.meta_controller import (
    VOCABULARY, MetaController, MetaControllerConfig, MetaDecision, sentence_word_ids, shift_pointer,
)
from hcrl_ros.world.tasks import SEEN_INSTRUCTIONS, parse_instruction


def _lists(batch, length=3):
    ins = torch.zeros(batch, 20, 2, dtype=torch.long)
    table = [(i.kind, i.obj) for i in SEEN_INSTRUCTIONS]
    for b in range(batch):
        for j in range(length):
            ins[b, j] = torch.tensor(table[(3 * b + j) % len(table)])
    return ins, torch.full((batch,), length)


def test_pointer_shift_follows_eq7():
    p = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    assert torch.equal(shift_pointer(p, torch.tensor([[0.0, 0.0, 1.0]])), torch.tensor([[0.0, 0.0, 1.0, 0.0]]))
    assert torch.equal(shift_pointer(p, torch.tensor([[1.0, 0.0, 0.0]])), torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    assert torch.equal(shift_pointer(p, torch.tensor([[0.0, 1.0, 0.0]])), p)
    mixed = shift_pointer(p, torch.tensor([[0.2, 0.5, 0.3]]))
    assert torch.allclose(mixed, torch.tensor([[0.2, 0.5, 0.3, 0.0]]))


def test_pointer_stays_a_distribution_at_the_edges_and_over_many_soft_steps():
    torch.manual_seed(0)
    p = torch.softmax(torch.randn(5, 20), -1)
    for _ in range(50):
        p = shift_pointer(p, torch.softmax(torch.randn(5, 3), -1))
        assert torch.all(p >= 0)
        assert torch.allclose(p.sum(1), torch.ones(5), atol=1e-5)
    edge = torch.zeros(1, 20)
    edge[0, -1] = 1.0
    assert torch.equal(shift_pointer(edge, torch.tensor([[0.0, 0.0, 1.0]])), edge)


def test_bag_of_words_embedding_and_unknown_words():
    model = MetaController()
    ids = sentence_word_ids("Pick up all milk")
    assert [VOCABULARY[i] for i in ids] == ["pick", "up", "all", "milk"]
    words = model.word_embedding.weight
    assert torch.allclose(model.embed_sentence("Pick up all milk"), words[ids].sum(0))
    with pytest.raises(ValueError, match="unknown word 'unicorn'"):
        sentence_word_ids("Visit unicorn")
    with pytest.raises(ValueError, match="empty"):
        sentence_word_ids("   ")


def test_memory_is_bag_of_words_of_each_instruction_and_masks_padding():
    model = MetaController()
    ins, num = _lists(2, 3)
    memory, mask = model.encode_instructions(ins, num)
    assert memory.shape == (2, 20, 256) and mask.shape == (2, 20)
    assert mask[:, :3].eq(1).all() and mask[:, 3:].eq(0).all()
    first = parse_instruction(f"{SEEN_INSTRUCTIONS[0].text}")
    assert torch.allclose(memory[0, 0], model.embed_sentence(first.text), atol=1e-6)
    assert memory[:, 3:].abs().sum() == 0


def test_soft_scheme_reduces_to_hard_when_update_and_shift_are_one_hot():
    torch.manual_seed(1)
    hard = MetaController(MetaControllerConfig(update_scheme="hard"))
    soft = MetaController(MetaControllerConfig(update_scheme="soft"))
    soft.load_state_dict(hard.state_dict())
    B = 4
    ins, num = _lists(B)
    memory, mask = hard.encode_instructions(ins, num)
    obs = torch.zeros(B, 18, 10, 10)
    obs[:, 0, 2, 3] = 1
    state = hard.initial_state(B)._replace(started=torch.ones(B, dtype=torch.bool))
    # Make c_t = 1 and l_t = +1 one-hot in both by saturating the heads' biases.
    for m in (hard, soft):
        with torch.no_grad():
            m.update_head.weight.zero_(); m.update_head.bias.fill_(50.0)
            last = m.shift_head[-1]
            last.weight.zero_(); last.bias.copy_(torch.tensor([-50.0, -50.0, 50.0]))
    forced = MetaDecision(torch.ones(B, dtype=torch.bool), torch.full((B,), 2), torch.zeros(B, dtype=torch.long),
                          torch.zeros(B, dtype=torch.long))
    _, _, next_hard = hard.decide(obs, torch.ones(B), state, memory, mask, forced=forced)
    _, _, next_soft = soft.decide(obs, torch.ones(B), state, memory, mask, forced=forced)
    assert torch.allclose(next_hard.pointer, next_soft.pointer, atol=1e-6)
    assert torch.allclose(next_hard.retrieved, next_soft.retrieved, atol=1e-5)
    assert torch.equal(next_hard.pointer.argmax(1), torch.ones(B, dtype=torch.long))


def test_hard_scheme_keeps_everything_when_not_updating():
    torch.manual_seed(2)
    model = MetaController(MetaControllerConfig(update_scheme="hard"))
    B = 3
    ins, num = _lists(B)
    memory, mask = model.encode_instructions(ins, num)
    state = model.initial_state(B)._replace(started=torch.ones(B, dtype=torch.bool),
                                            verb=torch.tensor([1, 2, 0]), target=torch.tensor([4, 5, 6]))
    forced = MetaDecision(torch.zeros(B, dtype=torch.bool), torch.full((B,), 2), torch.zeros(B, dtype=torch.long),
                          torch.zeros(B, dtype=torch.long))
    _, decision, nxt = model.decide(torch.zeros(B, 18, 10, 10), torch.zeros(B), state, memory, mask, forced=forced)
    assert torch.equal(nxt.pointer, state.pointer)
    assert torch.equal(nxt.verb, state.verb) and torch.equal(nxt.target, state.target)


def test_first_step_of_an_episode_always_updates_and_reset_rows_restarts_only_those():
    model = MetaController()
    B = 4
    ins, num = _lists(B)
    memory, mask = model.encode_instructions(ins, num)
    state = model.initial_state(B)
    forced = MetaDecision(torch.zeros(B, dtype=torch.bool), torch.ones(B, dtype=torch.long),
                          torch.full((B,), 2), torch.full((B,), 7))
    _, decision, nxt = model.decide(torch.zeros(B, 18, 10, 10), torch.ones(B), state, memory, mask, forced=forced)
    assert decision.update.all() and nxt.started.all() and torch.equal(nxt.target, torch.full((B,), 7))
    again = model.reset_rows(nxt, torch.tensor([1, 3]))
    assert again.started.tolist() == [True, False, True, False]
    assert torch.equal(again.target, torch.tensor([7, 0, 7, 0]))


def test_no_temporal_abstraction_updates_every_step():
    model = MetaController(MetaControllerConfig(update_scheme="none"))
    B = 8
    ins, num = _lists(B)
    memory, mask = model.encode_instructions(ins, num)
    state = model.initial_state(B)._replace(started=torch.ones(B, dtype=torch.bool))
    _, decision, _ = model.decide(torch.zeros(B, 18, 10, 10), torch.zeros(B), state, memory, mask)
    assert decision.update.all()


def test_unknown_update_scheme_is_a_clear_error():
    with pytest.raises(ValueError, match="update_scheme 'sometimes'"):
        MetaControllerConfig(update_scheme="sometimes")
