"""FoAR's RGB branch of the contact classifier: the ResNet18 trunk under torchvision's names (its ImageNet weights
load strictly; bad files fail naming the file and the fix), the classifier image in the cache and in live
observations (one function, identical images), augmentation (never moved, jittered as FoAR), the loud warning of a
run without ImageNet weights, and that caches and samples without images are untouched. Data tests use a real
sim-rig episode (recorded once per module with `adaptac-collect record --rig sim`)."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from episode_factory import record_sim_episodes
from test_policy_e2e import observation_from_messages
from test_policy_train import ForceStats, tiny_config

from adaptac_collect.contract import codec, schema
from adaptac_collect.contract.reader import Episode
from adaptac_collect.devices.base import RGBDFrame
from adaptac_collect.session.policy_controller import Observation
from policy.config import ContactGatingConfig, policy_config
from policy.data import PolicyDataset
from policy.data import augment as aug
from policy.data.extract import classifier_image
from policy.data_config import AugmentationConfig, DataConfig
from policy.inference import ObservationBuilder, ObservationError
from policy.models import AdapTacPolicy
from policy.models.image import ImageEncoderWeightsError, ResNet18Features
from policy.training import Trainer

EPISODE_SECONDS = 4
FOAR = policy_config("foar", size="tiny")
FOAR_DATA = DataConfig.matching(FOAR).with_workspace("sim")
PLAIN_DATA = DataConfig.matching(policy_config("ours", size="tiny")).with_workspace("sim")
TORCHVISION_RESNET18_PARAMETERS = 11_689_512  # torchvision's documented num_params of resnet18 (fc included)


# ---- the trunk: torchvision's names and shapes -----------------------------------------------------------------------
def torchvision_resnet18_shapes() -> dict[str, tuple[int, ...]]:
    """torchvision.models.resnet18's state dict, written out from its documented architecture: a 7x7/2 stem conv
    (conv1, bn1), four stages layer1..layer4 of two BasicBlocks (conv1/bn1/conv2/bn2, 3x3) of 64, 128, 256, 512
    channels, a 1x1/2 conv + BN shortcut (downsample.0/.1) in the first block of layer2..4, and fc 512 -> 1000."""
    def bn(prefix: str, c: int) -> dict:
        return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}

    shapes = {"conv1.weight": (64, 3, 7, 7), **bn("bn1", 64)}
    previous = 64
    for layer, width in zip((1, 2, 3, 4), (64, 128, 256, 512)):
        for block in (0, 1):
            prefix, inputs = f"layer{layer}.{block}", previous if block == 0 else width
            shapes[f"{prefix}.conv1.weight"] = (width, inputs, 3, 3)
            shapes.update(bn(f"{prefix}.bn1", width))
            shapes[f"{prefix}.conv2.weight"] = (width, width, 3, 3)
            shapes.update(bn(f"{prefix}.bn2", width))
            if block == 0 and layer > 1:
                shapes[f"{prefix}.downsample.0.weight"] = (width, inputs, 1, 1)
                shapes.update(bn(f"{prefix}.downsample.1", width))
        previous = width
    shapes.update({"fc.weight": (1000, 512), "fc.bias": (1000,)})
    return shapes


def fake_imagenet_state(seed: int = 0, with_batch_counts: bool = True) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in torchvision_resnet18_shapes().items():
        if name.endswith("num_batches_tracked"):
            if with_batch_counts:
                state[name] = torch.tensor(7, dtype=torch.long)
        elif name.endswith("running_var"):
            state[name] = torch.rand(shape, generator=g) + 0.5
        else:
            state[name] = torch.randn(shape, generator=g)
    return state


def test_the_key_list_is_torchvisions_resnet18():
    shapes = torchvision_resnet18_shapes()
    learned = sum(int(np.prod(s)) for k, s in shapes.items() if not k.split(".")[-1].startswith(("running",
                                                                                                   "num_batches")))
    assert learned == TORCHVISION_RESNET18_PARAMETERS  # the written-out list is the documented network
    trunk = ResNet18Features()
    expected = {k: s for k, s in shapes.items() if not k.startswith("fc.")}
    assert {k: tuple(v.shape) for k, v in trunk.state_dict().items()} == expected
    assert trunk(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape == (2, 512)


@pytest.mark.parametrize("with_batch_counts", [True, False])
def test_torchvision_imagenet_weights_load_strictly(tmp_path, with_batch_counts):
    """A state dict with torchvision's keys and shapes (fc included, as resnet18-f37072fd.pth has it) loads;
    files saved before BatchNorm counted batches lack num_batches_tracked and load too."""
    state = fake_imagenet_state(with_batch_counts=with_batch_counts)
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(state, path)
    trunk = ResNet18Features(path)
    for name, value in trunk.state_dict().items():
        if name in state:
            assert torch.equal(value, state[name]), name
    # the policy's config reaches it: FoAR's classifier starts from the file
    gating = dataclasses.replace(FOAR.contact_gating, image_encoder_weights=str(path))
    model = AdapTacPolicy(dataclasses.replace(FOAR, contact_gating=gating))
    assert torch.equal(model.fusion.image_encoder.get_submodule("layer3.0.downsample.0").weight,
                       state["layer3.0.downsample.0.weight"])


def test_bad_weights_files_name_the_file_and_the_fix(tmp_path):
    def fails(path: Path, match: str):
        with pytest.raises(ImageEncoderWeightsError, match=match) as info:
            ResNet18Features(path)
        message = str(info.value)
        assert str(path) in message and "resnet18-f37072fd.pth" in message and "image_encoder_weights" in message

    fails(tmp_path / "absent.pth", "not found")
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"\x00not a torch file" * 100)
    fails(corrupt, "does not load")
    renamed = fake_imagenet_state()
    renamed["layer1.0.conv_1.weight"] = renamed.pop("layer1.0.conv1.weight")
    torch.save(renamed, tmp_path / "renamed.pth")
    fails(tmp_path / "renamed.pth", r"missing keys \['layer1.0.conv1.weight'\].*unexpected keys")
    resized = fake_imagenet_state()
    resized["layer2.0.conv1.weight"] = torch.zeros(128, 64, 5, 5)
    torch.save(resized, tmp_path / "resized.pth")
    fails(tmp_path / "resized.pth", r"wrong shapes \['layer2.0.conv1.weight \(128, 64, 5, 5\)")
    torch.save(torch.zeros(3), tmp_path / "tensor.pth")
    fails(tmp_path / "tensor.pth", "no state dict")


def test_a_foar_run_without_imagenet_weights_is_a_loud_warning(tmp_path):
    def Samples():  # in-memory samples whose statistics give FoAR a contact threshold
        return ForceStats(30.0, threshold_newton=6.5)

    with pytest.warns(UserWarning, match="RANDOM weights") as record:
        Trainer(tiny_config(tmp_path / "random", steps=1, **{"model.variant": "foar"}), dataset=Samples(), quiet=True)
    message = next(str(w.message) for w in record if "RANDOM" in str(w.message))
    assert "model.image_encoder_weights" in message and "resnet18-f37072fd.pth" in message
    assert "IMAGENET1K_V1" in message
    weights = tmp_path / "resnet18-f37072fd.pth"
    torch.save(fake_imagenet_state(), weights)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer = Trainer(tiny_config(tmp_path / "imagenet", steps=1, **{"model.variant": "foar",
                                                                        "model.image_encoder_weights": str(weights)}),
                          dataset=Samples(), quiet=True)
    assert not [w for w in caught if "RANDOM" in str(w.message)]
    assert torch.equal(trainer.policy.fusion.image_encoder.conv1.weight, torch.load(weights)["conv1.weight"])
    with warnings.catch_warnings(record=True) as caught:  # other variants have no RGB branch to warn about
        warnings.simplefilter("always")
        other = Trainer(tiny_config(tmp_path / "ours", steps=1), dataset=Samples(), quiet=True)
    assert not [w for w in caught if "RANDOM" in str(w.message)]
    assert not any(isinstance(m, ResNet18Features) for m in other.policy.modules())
    assert other.data_config.classifier_image_size is None
    with pytest.raises(ImageEncoderWeightsError, match="missing.pth"):
        missing = {"model.variant": "foar", "model.image_encoder_weights": str(tmp_path / "missing.pth")}
        Trainer(tiny_config(tmp_path / "missing", steps=1, **missing), dataset=Samples(), quiet=True)


# ---- the image in the data and in live observations ----------------------------------------------------------------
@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> list[Path]:
    """One real sim-rig episode (scripted grasp)."""
    return record_sim_episodes(tmp_path_factory.mktemp("episodes"), ["foar_0"], EPISODE_SECONDS)


def observation_at(sample, record: dict) -> Observation:
    """The device samples a live rig would have handed the policy at this frame, its colour image included."""
    obs = observation_from_messages(sample, record)
    color = codec.decode_color(sample.messages[schema.camera_color_topic("main")].message)
    return dataclasses.replace(obs, rgbd=dataclasses.replace(obs.rgbd, color=color))


def test_the_cached_image_is_the_live_builders_image_of_the_same_frame(episodes, tmp_path):
    size = FOAR.classifier_image_size
    assert FOAR_DATA.classifier_image_size == size == 112  # the tiny recipe's size
    assert policy_config("foar").classifier_image_size == 224  # FoAR's
    dataset = PolicyDataset(episodes, tmp_path / "cache", FOAR_DATA, train=False)
    by_time = {dataset.sample_time_ns(i): i for i in range(len(dataset))}
    topics = [schema.camera_depth_topic("main"), schema.camera_color_topic("main"), schema.TOPIC_TACTILE,
              schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE]
    compared = 0
    with Episode(episodes[0]) as episode:
        record = episode.calibration["camera/main"]
        builder = ObservationBuilder(record, dataset.config, dataset.hand_side)
        for sample in episode.aligned(FOAR_DATA.rate_hz, topics, mode="previous"):
            if sample.time_ns not in by_time or compared >= 4:
                continue
            cached = dataset[by_time[sample.time_ns]]["classifier_image"]
            obs = observation_at(sample, record)
            live = builder.build(obs)["classifier_image"]
            assert live.dtype == cached.dtype == np.uint8 and live.shape == cached.shape == (3, size, size)
            assert np.array_equal(live, cached)
            # ... and it is the whole RGB frame squashed to size x size (an area resize agrees to a few levels)
            area = cv2.resize(obs.rgbd.color, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
            assert np.abs(cached.astype(float) - area).mean() < 3.0
            compared += 1
    assert compared == 4
    no_color = dataclasses.replace(obs, rgbd=RGBDFrame(None, obs.rgbd.depth, 0, 0, 0))
    with pytest.raises(ObservationError, match="colour"):
        builder.build(no_color)
    # the samples batch into what FoAR's model takes, and its classifier reads them
    from policy.data import collate
    from policy.training.batches import model_batch

    batch = model_batch(collate([dataset[i] for i in range(2)]))
    assert batch["classifier_image"].dtype == torch.uint8 and batch["classifier_image"].shape == (2, 3, size, size)
    model = AdapTacPolicy(dataclasses.replace(FOAR, contact_gating=dataclasses.replace(
        FOAR.contact_gating, force_threshold_newton=1.0)))
    loss, metrics = model.compute_loss(batch)
    assert torch.isfinite(loss) and "contact_loss" in metrics


def test_caches_without_images_are_untouched_and_image_caches_are_their_own(episodes, tmp_path):
    cache = tmp_path / "cache"
    assert "classifier_image_size" not in PLAIN_DATA.cache_fields()  # so image-free caches keep their names
    assert FOAR_DATA.cache_hash() != dataclasses.replace(FOAR_DATA, classifier_image_size=None).cache_hash()
    plain = PolicyDataset(episodes, cache, PLAIN_DATA)
    assert plain.report.built == episodes
    assert "classifier_image" not in plain[0] and "classifier_image" not in plain._file(0)
    image = PolicyDataset(episodes, cache, FOAR_DATA)
    assert image.report.built == episodes and "classifier_image" in image[0]
    again = PolicyDataset(episodes, cache, PLAIN_DATA)
    assert again.report.reused == episodes and not again.report.built
    for key in ("cloud_coords", "tactile", "obs_net_force"):
        assert np.array_equal(again[3][key], plain[3][key])
    # the image-free hash is the one every cache file written so far is named by: the field joins it only when set
    assert plain.episodes[0].cache_file != image.episodes[0].cache_file
    # an episode without the colour stream cannot feed FoAR's RGB branch: the error names the file and the fix
    from test_policy_data import copy_episode
    from policy.data import EpisodeDataError

    colourless = copy_episode(episodes[0], tmp_path / "colourless.mcap", drop=(schema.camera_color_topic("main"),))
    with pytest.raises(EpisodeDataError, match="colour images.*image_size: null"):
        PolicyDataset([colourless], cache, FOAR_DATA)


def test_augmentation_never_moves_the_image_and_jitters_it_with_the_clouds_factors(episodes, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    plain = PolicyDataset(episodes, cache, FOAR_DATA, train=False)
    moved = PolicyDataset(episodes, cache, dataclasses.replace(FOAR_DATA, augmentation=AugmentationConfig(
        enabled=True, rotation_center="centroid")), normalizer=plain.normalizer, seed=1)
    i = len(plain) // 2
    assert not np.allclose(plain[i]["cloud_feats"].mean(0), moved[i]["cloud_feats"].mean(0), atol=1e-3)  # SE(3) acted
    assert np.array_equal(plain[i]["classifier_image"], moved[i]["classifier_image"])  # the image did not move
    starts = []
    jitter = aug.jitter_colors

    def recording(rng, rgb, config):
        starts.append(rng.bit_generator.state)
        return jitter(rng, rgb, config)

    monkeypatch.setattr(aug, "jitter_colors", recording)
    jittery = AugmentationConfig(enabled=True, color_jitter_probability=1.0)
    coloured = PolicyDataset(episodes, cache, dataclasses.replace(FOAR_DATA, use_color=True, augmentation=jittery),
                             normalizer=plain.normalizer, seed=2)
    image = coloured[i]["classifier_image"]
    assert len(starts) == 2 and starts[0] == starts[1]  # the image replays the cloud's draws: the same factors
    replay = np.random.Generator(np.random.PCG64())
    replay.bit_generator.state = starts[1]
    original = plain[i]["classifier_image"]
    expected = jitter(replay, original.transpose(1, 2, 0).reshape(-1, 3), jittery)
    expected = np.rint(expected).astype(np.uint8).reshape(original.shape[1], original.shape[2], 3).transpose(2, 0, 1)
    assert np.array_equal(image, expected) and not np.array_equal(image, original)
    assert image.dtype == np.uint8 and image.shape == original.shape
    starts.clear()
    grey = PolicyDataset(episodes, cache, dataclasses.replace(FOAR_DATA, augmentation=jittery),
                         normalizer=plain.normalizer, seed=2)
    assert not np.array_equal(grey[i]["classifier_image"], original) and len(starts) == 1  # no cloud colours


def test_classifier_image_rejects_what_is_not_an_rgb_frame():
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        classifier_image(np.zeros((4, 4), np.uint8), 32)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        classifier_image(np.zeros((4, 4, 3), np.float32), 32)
    with pytest.raises(ValueError, match="at least 32"):
        ContactGatingConfig(image_size=16)


def test_a_tiny_foar_trains_resumes_and_acts_on_a_live_frame(episodes, tmp_path):
    """The whole path on a real episode: FoAR trained from ImageNet-layout weights, resumed (the checkpoint, not the
    file, holds the trunk then), loaded for inference and run on a live frame built by the observation builder."""
    from policy.inference import Policy
    from policy.training.checkpoint import LAST_NAME

    weights = tmp_path / "resnet18-f37072fd.pth"
    torch.save(fake_imagenet_state(), weights)
    overrides = {"model.variant": "foar", "model.image_encoder_weights": str(weights),
                 "data.episodes": f"[{episodes[0]}]", "data.cache_dir": str(tmp_path / "cache"), "steps": 2,
                 "batch_size": 2, "checkpoint_every": 2}
    Trainer(tiny_config(tmp_path / "run", **overrides), quiet=True).run()
    last = tmp_path / "run" / "checkpoints" / LAST_NAME
    first = tmp_path / "run" / "checkpoints" / "step_00000002.pt"  # its config still names the weights file
    weights.unlink()  # resuming and acting need the checkpoint only
    Trainer(tiny_config(tmp_path / "run", **{**overrides, "steps": 3}), resume=last, quiet=True).run()
    assert Policy.load(first).model.fusion.image_encoder is not None
    policy = Policy.load(last)
    assert policy.data_config.classifier_image_size == 112 and policy.model.fusion.image_encoder is not None
    with Episode(episodes[0]) as episode:
        record = episode.calibration["camera/main"]
        topics = [schema.camera_depth_topic("main"), schema.camera_color_topic("main"), schema.TOPIC_TACTILE,
                  schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE]
        sample = episode.aligned(5.0, topics, mode="previous")[10]
    decision = policy.plan(observation_at(sample, record))
    assert 0.0 <= decision.info["contact_probability"] <= 1.0
    assert decision.info["ensemble_buffer"] in ("free", "contact")


def test_foar_checkpoints_saved_before_the_rgb_branch_load_as_a_forces_only_classifier():
    from policy.training.config import policy_config_from_dict

    saved = dataclasses.asdict(FOAR)
    del saved["contact_gating"]["image_size"], saved["contact_gating"]["image_encoder_weights"]
    restored = policy_config_from_dict(saved)
    assert restored.classifier_image_size is None and restored.contact_gating.image_encoder_weights is None
    assert policy_config_from_dict(dataclasses.asdict(FOAR)) == FOAR
