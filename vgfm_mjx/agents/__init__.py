from vgfm_mjx.agents.vgfm import VGFM, Batch, TrainState, VGFMConfig

__all__ = ('VGFM', 'Batch', 'TrainState', 'VGFMConfig')
