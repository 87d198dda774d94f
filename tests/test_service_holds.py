"""The dispatcher's holds on an atlas (sweep.service.dispatcher.Holds): a tracing and a validation of the same
atlas may overlap (the second is refused on the store lock), and the refused one ending must not free the atlas
for a campaign while the first still writes into it."""

from sweep.service.dispatcher import Holds


def test_one_of_two_overlapping_holds_ending_keeps_the_atlas_held():
    held = Holds()
    held.add("abc")  # a validation starts
    held.add("abc")  # a tracing of the same atlas, refused on the store lock ...
    held.discard("abc")  # ... ends
    assert "abc" in held and set(held) == {"abc"}
    held.discard("abc")  # the validation ends
    assert "abc" not in held and set(held) == set()
    held.discard("abc")  # discarding what is not held changes nothing (as set.discard)
    assert "abc" not in held and held["abc"] == 0 and set(held) == set()
