"""coworld-rl: CoWorld-VLA-style driving planners, trained in three supervised stages and then
fine-tuned with reinforcement learning over the diffusion planner's denoising chain, on
highway-env scenes scored with NAVSIM's PDMS / EPDMS."""

__version__ = "0.1.0"
