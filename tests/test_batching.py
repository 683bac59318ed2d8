import torch

from rpca_torch.batching import gather_rows, lengths_to_mask, packed_to_padded, padded_to_packed


def test_round_trip_with_empty_clouds(generator):
    x = torch.rand(9, 3, generator=generator)
    batch = torch.tensor([1, 1, 1, 3, 4, 4, 4, 4, 4])
    padded, lengths = packed_to_padded(x, batch)
    assert padded.shape == (5, 5, 3) and lengths.tolist() == [0, 3, 0, 1, 5]
    assert torch.equal(padded[1, :3], x[:3]) and not padded[0].any()
    assert torch.equal(padded_to_packed(padded, batch), x)


def test_num_clouds_adds_trailing_empty_clouds():
    padded, lengths = packed_to_padded(torch.rand(2, 2), torch.tensor([0, 0]), num_clouds=3)
    assert padded.shape == (3, 2, 2) and lengths.tolist() == [2, 0, 0]


def test_empty_input():
    padded, lengths = packed_to_padded(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long))
    assert padded.shape == (0, 0, 3) and lengths.shape == (0,)


def test_gradients_flow_through_both_directions(generator):
    x = torch.rand(6, 2, generator=generator, requires_grad=True)
    batch = torch.tensor([0, 0, 0, 1, 1, 2])
    padded, _ = packed_to_padded(x, batch)
    padded_to_packed(padded * 3, batch).sum().backward()
    assert torch.equal(x.grad, torch.full_like(x, 3.0))


def test_mask():
    assert lengths_to_mask(torch.tensor([0, 2]), 3).tolist() == [[False] * 3, [True, True, False]]


def test_gather_rows_equals_advanced_indexing(generator):
    """One index_select gives table[index] for tables of any trailing shape, empty indices included."""
    index = torch.randint(0, 50, (7, 5), generator=generator)
    for table in (torch.randn(50, generator=generator), torch.randn(50, 3, generator=generator)):
        assert torch.equal(gather_rows(table, index), table[index])
        assert torch.equal(gather_rows(table, index[:, 0]), table[index[:, 0]])
        assert gather_rows(table, index[:0]).shape == table[index[:0]].shape
