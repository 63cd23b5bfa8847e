# A small model of the paper's structure for this 2-core CPU (provisional sizing; see README).
T: 50
image_size: 64
glimpse_size: 40
vision_channels: [4, 8, 8]
kernel: 3
deconv_kernel: 4
proprio_units: [64, 64, 32]
n_ref: 10
readout_hidden: 64
d_dim: 64
z_dim: 10
tau: 10.0
lang_units: 40
pb_dim: 10
w: 0.05
k: 100.0
epochs: 60
batch_size: 20
lr: 2.0e-3
lr_table: 3.0e-2
grad_clip: 0.2
checkpoint_every: 5
num_threads: 1
