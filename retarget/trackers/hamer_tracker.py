"""HaMeR (Pavlakos et al. 2024) behind the `HandTracker` interface, with MediaPipe as its hand-box detector.

HaMeR's own demo finds hands with a ViTDet person detector plus ViTPose (0.5-2 s per frame); here MediaPipe's 2D
keypoints give the box, so one HaMeR crop forward (~32 ms on an RTX 3090) is the only extra cost.
HaMeR is not on PyPI: install it from its repository (github.com/geopavlakos/hamer) with its checkpoints
(`fetch_demo_data.sh`) and `MANO_RIGHT.pkl`.
"""

from __future__ import annotations

import numpy as np

from retarget.camera import CameraIntrinsics
from retarget.config import WRIST, TrackerConfig
from retarget.mano_frame import to_mano_frame
from retarget.trackers.base import DEFAULT_CLOCK_NS, HandTracker, check_image, nan_frame, tracked_frame
from retarget.trackers.mediapipe_tracker import MediaPipeHandTracker
from retarget.trackers.types import ClockNs, OperatorHandFrame

HAMER_INSTALL_HINT = (
    "the HaMeR tracker backend needs the `hamer` package, which is not installed. Install the `hamer` extra "
    "(pip install 'adaptac[hamer]'), then HaMeR itself from github.com/geopavlakos/hamer (pip install -e .[all] in "
    "its checkout, plus its checkpoints from fetch_demo_data.sh and MANO_RIGHT.pkl under _DATA/data/mano), or use "
    "TrackerConfig.backend = 'mediapipe'"
)


def _import_hamer():
    try:
        import torch
        from hamer.datasets.vitdet_dataset import ViTDetDataset
        from hamer.models import DEFAULT_CHECKPOINT, load_hamer
        from hamer.utils import recursive_to
        from hamer.utils.renderer import cam_crop_to_full
    except ImportError as exc:
        raise ImportError(f"{HAMER_INSTALL_HINT} ({exc})") from exc
    return torch, ViTDetDataset, DEFAULT_CHECKPOINT, load_hamer, recursive_to, cam_crop_to_full


class HamerHandTracker(HandTracker):
    def __init__(self, config: TrackerConfig | None = None, box_tracker: MediaPipeHandTracker | None = None,
                 clock_ns: ClockNs | None = None):
        self.config = config or TrackerConfig(backend="hamer")
        self.side = self.config.side
        self.clock_ns = clock_ns or DEFAULT_CLOCK_NS
        (self._torch, self._dataset_cls, default_checkpoint, load_hamer, self._recursive_to, self._cam_crop_to_full) = (
            _import_hamer()
        )
        hcfg = self.config.hamer
        checkpoint = hcfg.checkpoint_path or default_checkpoint
        self._model, self._model_cfg = load_hamer(checkpoint)
        wants_cuda = hcfg.device.startswith("cuda")
        self._device = self._torch.device(hcfg.device if wants_cuda and self._torch.cuda.is_available() else "cpu")
        self._model = self._model.to(self._device).eval()
        self._boxes = box_tracker or MediaPipeHandTracker(self.config, self.clock_ns)

    def _hand_box(self, keypoints_2d: np.ndarray, width: int, height: int) -> np.ndarray:
        lo, hi = keypoints_2d.min(axis=0), keypoints_2d.max(axis=0)
        pad = (hi - lo) * self.config.hamer.box_padding
        lo = np.maximum(lo - pad, 0.0)
        hi = np.minimum(hi + pad, [width - 1, height - 1])
        return np.concatenate([lo, hi])

    def track(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> OperatorHandFrame:
        image_rgb = check_image(image_rgb)
        best, other = self._boxes.select(self._boxes.detect(image_rgb, timestamp_ns))
        keep = image_rgb if self.config.keep_image else None
        if best is None:
            if other is not None:
                return nan_frame(timestamp_ns, other.handedness, other.score, keep, self.clock_ns)
            return nan_frame(timestamp_ns, image=keep, clock_ns=self.clock_ns)
        h, w = image_rgb.shape[:2]
        box = self._hand_box(best.keypoints_2d, w, h)
        is_right = 1 if self.side == "right" else 0
        # HaMeR's dataset takes the image as OpenCV BGR.
        dataset = self._dataset_cls(
            self._model_cfg,
            np.ascontiguousarray(image_rgb[:, :, ::-1]),
            box[None],
            np.array([is_right]),
            rescale_factor=self.config.hamer.box_rescale_factor,
        )
        batch = self._torch.utils.data.default_collate([dataset[0]])
        batch = self._recursive_to(batch, self._device)
        with self._torch.no_grad():
            out = self._model(batch)
        sign = 2 * is_right - 1  # left hands are flipped inside HaMeR
        pred_cam = out["pred_cam"].clone()
        pred_cam[:, 1] = sign * pred_cam[:, 1]
        img_size = batch["img_size"].float()
        focal = self._model_cfg.EXTRA.FOCAL_LENGTH / self._model_cfg.MODEL.IMAGE_SIZE * img_size.max()
        cam_t = (
            self._cam_crop_to_full(pred_cam, batch["box_center"].float(), batch["box_size"].float(), img_size, focal)[0]
            .cpu()
            .numpy()
        )
        keypoints = out["pred_keypoints_3d"][0].cpu().numpy().astype(np.float64)  # OpenPose order == MediaPipe
        keypoints[:, 0] = sign * keypoints[:, 0]
        camera_points = keypoints + cam_t  # camera frame, HaMeR's virtual focal length
        focal = float(focal)
        pixels = np.stack(
            [focal * camera_points[:, 0] / camera_points[:, 2] + w / 2.0,
             focal * camera_points[:, 1] / camera_points[:, 2] + h / 2.0],
            axis=1,
        )  # fmt: skip
        frame = tracked_frame(
            keypoints, pixels, best.handedness, best.score, timestamp_ns, image_rgb, self.config, depth, intrinsics,
            self.clock_ns,
        )
        if frame.tracked and (depth is None or intrinsics is None):
            # HaMeR's own translation is usually better than PnP on its own re-projection; rescale it from
            # HaMeR's virtual focal length to the real one when intrinsics are known.
            _, rotation = to_mano_frame(keypoints, self.side)
            scale = 1.0 if intrinsics is None else intrinsics.fx / focal
            frame.wrist_pose_camera[:3, :3] = rotation
            frame.wrist_pose_camera[:3, 3] = camera_points[WRIST] * np.array([1.0, 1.0, scale])
        return frame

    def close(self) -> None:
        self._boxes.close()
