"""TraversalConfig: validation names the flag and its valid values; presets and specs."""

import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.config import CHOICES, FIELDS, PRESETS, parse_config_spec


@pytest.mark.parametrize("flag,value,message", [
    ("loop", "do_while", "while_while, if_if"),
    ("postpone", 3, "0, 1, 2"),
    ("postpone", True, "0, 1, 2"),
    ("persistent", 1, "False, True"),
    ("int_minmax", "yes", "False, True"),
    ("node_fetch", "ldg", "gather, texture"),
    ("triangle_fetch", "tex", "gather, texture"),
    ("triangle_test", "plucker", "woop, moller_trumbore, watertight"),
    ("layout", "bvh4", "bvh2, cwbvh8"),
    ("stack_size", 1, "2 to 1024"),
    ("stack_size", 64.0, "2 to 1024"),
    ("stack_top", 5, "0, 1, 2, 3, 4"),
    ("any_hit_order", "random", "nearest, slot, farthest"),
    ("fetch_threshold", 0.0, "0 < x <= 1"),
    ("fetch_threshold", 0.6, "warp vote"),
])
def test_invalid_values_name_the_valid_ones(flag, value, message):
    with pytest.raises(ValueError, match=flag) as e:
        dk.TraversalConfig(**{flag: value})
    assert message in str(e.value)


def test_invalid_combination():
    with pytest.raises(ValueError, match="postpone=1 needs loop='while_while'"):
        dk.TraversalConfig(loop="if_if", postpone=1)


def test_every_listed_value_is_accepted_somewhere():
    for flag, values in CHOICES.items():
        for v in values:
            base = ({"loop": "while_while"} if flag == "postpone" else {"layout": "cwbvh8"} if flag == "stack_top"
                    else {"layout": "cwbvh8", "packet": 4} if flag == "packet_planes"
                    else {"layout": "cwbvh8", "packet": 4, "packet_planes": True} if flag == "child_loop" else {})
            assert getattr(dk.TraversalConfig(**base, **{flag: v}), flag) == v


def test_packet_planes_without_8_wide_packets_is_the_config_without_it():
    """packet_planes reads as false where no kernel reads it, so that equal kernels are equal configs."""
    assert dk.TraversalConfig(packet_planes=True) == dk.TraversalConfig()
    assert dk.TraversalConfig(layout="cwbvh8", packet_planes=True) == dk.TraversalConfig(layout="cwbvh8")
    assert dk.TraversalConfig(packet=4, packet_planes=True) == dk.TraversalConfig(packet=4)
    assert dk.TraversalConfig(layout="cwbvh8", packet=4, packet_planes=True).packet_planes


def test_child_loop_without_packet_planes_is_the_config_without_it():
    """child_loop, a form of the packet_planes kernels, reads as false where none is traced."""
    assert dk.TraversalConfig(layout="cwbvh8", packet=8, child_loop=True) == dk.TraversalConfig(layout="cwbvh8",
                                                                                                 packet=8)
    assert dk.TraversalConfig(packet=8, packet_planes=True, child_loop=True) == dk.TraversalConfig(packet=8)
    assert dk.TraversalConfig(layout="cwbvh8", packet=8, packet_planes=True, child_loop=True).child_loop
    assert parse_config_spec("baseline:layout=cwbvh8:child_loop=true") == dk.TraversalConfig(layout="cwbvh8")


def test_presets_and_specs():
    assert set(PRESETS) >= {"tesla", "fermi", "kepler", "baseline"}
    k = dk.resolve_config("kepler")
    assert k.postpone == 2 and k.int_minmax
    assert parse_config_spec("kepler:postpone=0:int_minmax=false") == k.replace(postpone=0, int_minmax=False)
    assert isinstance(dk.resolve_config("auto"), dk.TraversalConfig)
    with pytest.raises(ValueError, match="valid presets"):
        dk.resolve_config("maxwell")
    with pytest.raises(ValueError, match="valid flags"):
        parse_config_spec("kepler:warp_vote=true")
    with pytest.raises(ValueError, match="flag=value"):
        parse_config_spec("kepler:postpone")
    assert set(k.flags()) == set(FIELDS)
