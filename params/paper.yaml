# The paper's model and training hyper-parameters (meant for a GPU).  Keys: see
# fep_language_robot/model/config.py; override any of them with --set key=value.
T: 50
image_size: 64
glimpse_size: 40
vision_channels: [16, 32, 64]
kernel: 5
deconv_kernel: 6
proprio_units: [256, 128, 64]
n_ref: 10
readout_hidden: 256
d_dim: 256
z_dim: 20
tau: 50.0
lang_units: 40
pb_dim: 10
w: 0.05
k: 100.0
epochs: 5000
batch_size: 5
lr: 5.0e-4
lr_table: 1.5e-2
grad_clip: 0.2
checkpoint_every: 50
# On a CPU with bf16 matrix units (AMX), --set product_dtype=bfloat16 trains about 1.25x
# faster (the per-step products in bf16, weight gradients in float32; see the README).
