# The demo's configuration, sized for 2 CPU cores (its training time: docs/benchmarks.md).
# CNN width 0.35, not 0.25: over six seeds its attitude error is steadier (docs/chinet.md).
input: {width: 186, height: 122}
net: {width: 0.35, hidden: 128, lstm_layers: 2, dropout: 0.2, zoneout_h: 0.15, zoneout_c: 0.15, position_skip: true}
stage1: {epochs: 15, samples: 2000, az_step: 30, el_step: 30, depth_bins: 4, batch: 32, lr: 0.002, cycles: 5}
stage2: {epochs_cnn: 40, epochs_rnn: 100, batch: 32, lr: 0.002, cycles: 5, window: 8, stride: 4, chunk_lengths: [16, 32, 64, 128], chunks: 16, feature_copies: 4}
stage3: {epochs: 20, lr: 0.0001, step_every: 9, gamma: 0.5, patience: 5, train_cnn: false}
augment: {zoom: 0.3, brightness: 0.2, contrast: 0.2, blur_p: 0.3, noise: 0.02, dropout_p: 0.01, rot_deg: 2.0}
val_fraction: 0.15
seed: 0
