# A small model of the paper's structure for this 2-core CPU: paper.yaml with only the keys
# below changed.  Keys: see fep_language_robot/model/config.py; override any of them with
# --set key=value.
#
# Sized by measurement on the shared 2-core CPU (torch 2.13 CPU build, 1 thread, load 2-3 from
# other jobs), `fep bench train --preset cpu --batch 20`:
#   training at 32 pixels, batch 20, compile: 0.030 s a sequence on a 2-core AMD EPYC with
#   AVX-512, 0.042-0.054 on one with AVX2 only (eager 0.05-0.065); an epoch of the shipped data
#   (960 sequences) 28-31 s there, 40-77 s here with another job on the other core, so the 52
#   epochs 24-42 minutes; 0.64 M parameters (docs/benchmarks.md).
#   planning iteration (5 samples, 49 steps, forward + backward, weights frozen): 0.71-0.80 s
#   on the AVX2 EPYC, 4 iterations a plan (`fep bench plan`): the floor is set by the work of
#   every step on the frames (working-memory warps and fusion, ~4 convolutions) and its
#   backward, not by the layer sizes.
# Choices against the paper preset, each measured:
#   conv_mode fused: one conv per ConvLSTM layer instead of three (17% faster per step);
#   kernel 3 / deconv 4 instead of 5 / 6; 4/8/8 maps, LSTMs 64/64/32, d 64, z 10;
#   k = 1: with k = 100 the binding term pulls every PB onto the (still sentence-blind) PB-tilde
#   early in training and the language term stalls (toy run: language error 2.2 vs 0.11 after
#   200 epochs, vision and joint errors alike);
#   tau 10 (the authors' 50 barely moves d within a 49-step sequence at this size);
#   lr 2e-3 and batch 20 (fewer, larger steps per epoch are cheaper per sequence).
# The path from the sentence to the arm, each part measured on `fep bench yardstick`
# (four grasp sentences x 20 scenes shared by all four, 80 demos):
#   obs_ratio 0: train in the planning regime (frame 0 and the latents only after step 1);
#   pb_drive, pb_per_sentence, pb_init_std 1: one PB per sentence that biases every layer's
#   gates (model/task.py); with the paper's wiring the generated joints did not depend on PB;
#   use_attention false: the learned window zoomed onto the arm (scale 0.5, y -0.41 by epoch
#   20, pulled by the focal term) and lost the cubes, so the joints could not depend on them;
#   keypoints: soft-argmax positions of the visual maps into the proprioceptive layers;
#   keypoints_only: and nothing else of vision (not the flattened maps): with 80 scenes the
#   plans in 5 new scenes succeed 19/20 (joint MAE 0.016) after 40 epochs, against 2/20 (0.152,
#   still at the mean trajectory) with the flattened maps too; with 20 scenes either way the
#   model memorises its scenes (README, "New scenes: memorised or generalised");
#   lr 3e-3 (batch 10 at 64 pixels, for more updates an epoch while the joint loss stayed at
#   the mean trajectory for about 500 updates; with the pointers that plateau is gone, and at
#   32 pixels batch 20, below).
#   forget_bias and the length curriculum (T_start, T_epochs), in this preset for a while to
#   leave the mean trajectory sooner, are off again: with both, the descent after the plateau
#   was slower (joint loss 7.7 at epoch 40 against 4.5 without, the same data and additive PBs)
#   and the learned puts came later (5/22 succeeded in new scenes at epoch 80 against 8/22 at
#   epoch 40 without; docs/experiments.md, "Why the puts come late"; one seed each).
#   pb_additive: the PBs kept at V[verb] + N[noun] (model/config.py): with 6 of split A1's
#   training cells set aside as validation compositions (`fep bench time-to-quality
#   --validation 6`, 26 cells, 80 epochs), the validation compositions' plans of new scenes
#   succeeded 19 of 60 times over epochs 40-80 against 2 of 60 with free PBs, the learned
#   sentences' 44 of 80 against 32 of 80 (docs/experiments.md, "Validation compositions on the
#   full problem"; one seed).
#   pointers 2, pointer_weight 10: two positions of the first frame on maps PB selects (the
#   sentence's object and a put's base), taught by a term from the demos' scene cells: on 8
#   validation compositions plans of new scenes succeeded 34 of 48 times against 6 of 48, and
#   the plateau at the mean trajectory was gone (docs/experiments.md, "Pointers").
#   image_size 32 (the whole frame, no attention window: glimpse_size 32), batch 20: epochs of
#   28-31 s against 57-222 s at 64 pixels with batch 10; U-P and T >= 80 % on new scenes after
#   13.2 training minutes against 48 (`fep bench time-to-quality`, docs/benchmarks.md) and the
#   same final quality on learned sentences (docs/shipped.md);
#   pb_dim 16, pb_noun_dims 6, pointer_blocks both: PB = [V[verb], N[noun]] on separate dims, the
#   object pointer reading the noun's block and a put's base pointer the verb's, so that a noun
#   seen as a put's object in one composition cannot move the base pointer: on 8 validation
#   compositions 44 of 48 plans succeeded against 37 of 48 (docs/experiments.md, "Pointers that
#   read their word's block of PB"); at 64 pixels the same keys stalled (pointer term 0.33-0.42).
#   drive_blocks verb: the task drive's gate biases read the verb's block of PB alone, so that
#   the noun reaches the layers only through where the object pointer lands: on 8 validation
#   compositions 38 of 48 plans succeeded against 34 of 48, their vis + prop error 0.016 / 0.020
#   against 0.032 / 0.028, side by side on one machine (docs/experiments.md, "The task drive
#   without the noun");
#   epochs 52, the step size on a cosine from epoch 44: at the constant step a loss spike at
#   epoch 48 took the puts (T 20/32 after 29/32 at 44); from 44 on a cosine, T 32/32 at 48
#   (docs/shipped.md).
base: paper
obs_ratio: 0.0
pb_drive: true
pb_per_sentence: true
pb_init_std: 1.0
use_attention: false
image_size: 32
glimpse_size: 32
keypoints: true
keypoints_only: true
vision_channels: [4, 8, 8]
kernel: 3
deconv_kernel: 4
conv_mode: fused
proprio_units: [64, 64, 32]
readout_hidden: 64
d_dim: 64
z_dim: 10
tau: 10.0
k: 1.0
epochs: 52
lr_schedule: cosine
lr_decay_start: 44
batch_size: 20
lr: 3.0e-3
lr_table: 3.0e-2
checkpoint_every: 5
num_threads: 1
pb_additive: true
pointers: 2
pointer_weight: 10.0
pb_dim: 16
pb_noun_dims: 6
pointer_blocks: both
drive_blocks: verb
