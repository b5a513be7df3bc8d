# Point-encoder pretraining (spslam-pipeline pretrain-encoder): the recipe of the shipped weights
# spslam/weights/point_encoder.pt. Every key is a spslam.pretrain.PretrainConfig field; an unknown
# key is an error. Not a scan recipe: it has its own loader and no inheritance.
seed: 0
threads: 1
steps: 1200
views_per_step: 4
width: 64
height: 48
focal: 525.0
depth_min: 0.5
depth_max: 2.5
noisy_fraction: 0.5
queries_per_voxel: 8
voxel_size: 0.04
truncation: 0.08
normal_radius_px: 2
full_weight_points: 32
hidden: 64
embed_dim: 8
decoder_hidden: 32
decoder_layers: 2
point_input: none
lr: 0.001
lr_final: 0.1
code_reg: 0.001
val_views: 64
val_every: 50
