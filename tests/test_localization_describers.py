"""A descriptor map records its describer; localisation rebuilds exactly that describer and
refuses PinNet weights other than the ones the map was built with."""

from __future__ import annotations

import pytest

from pinnet.localization.describers import DescriberSpec, DescriberUnavailable, describer_from_spec, make_describer


def test_fpfh_spec_round_trips_through_json():
    describer, spec = make_describer("fpfh", 40.0)
    assert spec.name == "fpfh" and spec.config["max_range"] == 40.0
    again = describer_from_spec(DescriberSpec.from_json(spec.to_json()))
    assert again.config == describer.config


def test_unknown_describer_and_misplaced_weights_are_clear_errors(tmp_path):
    with pytest.raises(DescriberUnavailable, match="choose one of fpfh, pinnet"):
        make_describer("sift", 40.0)
    with pytest.raises(DescriberUnavailable, match="FPFH has no weights"):
        make_describer("fpfh", 40.0, weights=tmp_path / "w.pt")


@pytest.mark.timeout(120)
def test_pinnet_map_refuses_other_weights(tmp_path, one_torch_thread):
    from pinnet.model import PinNet

    a = PinNet.from_config("cpu", seed=0).save(tmp_path / "a.pt")
    b = PinNet.from_config("cpu", seed=1).save(tmp_path / "b.pt")
    net, spec = make_describer("pinnet", 40.0, weights=a)
    assert spec.name == "pinnet" and len(spec.weights_sha256) == 64 and net.cfg.crop_radius == 40.0
    assert describer_from_spec(spec, weights=a).cfg.crop_radius == 40.0
    with pytest.raises(DescriberUnavailable, match="not the checkpoint this map was built with"):
        describer_from_spec(spec, weights=b)
    with pytest.raises(DescriberUnavailable, match="no PinNet weights"):
        describer_from_spec(spec, weights=tmp_path / "missing.pt")
