"""zenav's depth service: monodepth2-style depth network, pseudo-laser extraction,
depth training on simulator frames, and the batching Zenoh service
(:mod:`depth_service.service`: ``DepthService``, spawn target ``run_depth_service``).

Public API::

    from depth_service import build_depth_net, load_monodepth2, PseudoLaser
    model = load_monodepth2("mono_640x192")          # or build_depth_net("small")
    laser = PseudoLaser(model, hfov_deg=80, n_beams=10, range_min=0.12, range_max=3.5)
    ranges = laser(frames)                          # uint8 (B, H, W, 3) -> (B, 10) m
"""

from depth_service.model import (VARIANTS, DepthNet, build_depth_net, disp_to_depth,
                                 predict_depth)
from depth_service.monodepth2_io import (WeightsError, load_depth_checkpoint,
                                         load_depth_weights, load_monodepth2,
                                         save_depth_checkpoint, save_monodepth2)
from depth_service.pseudo_laser import PseudoLaser

__all__ = ["VARIANTS", "DepthNet", "PseudoLaser", "WeightsError", "build_depth_net",
           "disp_to_depth", "load_depth_checkpoint", "load_depth_weights",
           "load_monodepth2", "predict_depth", "save_depth_checkpoint", "save_monodepth2"]
