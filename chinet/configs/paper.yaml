# The paper's sizes (for a GPU): Darknet-19 at full width, 2 x 1000 LSTM units, 100/100/66 epochs,
# 10,000 Stage 1 samples, minibatch 128, windows of 8 frames with stride 4.
input: {width: 744, height: 490}
net: {width: 1.0, hidden: 1000, lstm_layers: 2, dropout: 0.2, zoneout_h: 0.15, zoneout_c: 0.15}
stage1: {epochs: 100, samples: 10000, az_step: 20, el_step: 20, depth_bins: 5, batch: 128, lr: 0.001, cycles: 5}
stage2: {epochs_cnn: 100, epochs_rnn: 100, batch: 128, lr: 0.001, cycles: 5, window: 8, stride: 4, chunk_lengths: [64, 128, 256, 512]}
stage3: {epochs: 66, lr: 0.0001, step_every: 9, gamma: 0.5, patience: 10, train_cnn: true}
augment: {zoom: 0.3, brightness: 0.2, contrast: 0.2, blur_p: 0.3, noise: 0.02, dropout_p: 0.01, rot_deg: 3.0}
val_fraction: 0.15
seed: 0
device: auto   # CUDA when present; bfloat16 autocast and channels_last there
amp: true
