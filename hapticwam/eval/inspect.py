"""Looking inside the model, in figures for notebooks: what the teacher reads
(:mod:`~hapticwam.eval.inspect_tactile`) and what a model predicts (:mod:`~hapticwam.eval.inspect_model`).

Windows are the numpy dicts of :func:`hapticwam.data.windows.make_window` (one window, no batch
axis).  Every plot returns its :class:`~matplotlib.figure.Figure` with a fixed number of axes
(no colour bars; value ranges go into the titles) and draws nothing for undefined (NaN)
centres of pressure.

=============================  =====  ====================================================
function                       axes   what
=============================  =====  ====================================================
plot_hht_inputs(w)             14     scene image, both gel images, robot state, the 8
                                      mechanical channels, wrench history, contact state
plot_gel_encoding(enc)         6      gel image -> frozen-VAE latent (16 x 8 x 8) -> decoded
plot_codec(w, codec)           26     per step: ΔF^z, packed frame, unpacked ΔF^z, CoP bumps,
                                      event band, wrench blocks, wrench values; the 4 action
                                      frames and the action round trip
plot_predicted_package(m, w)   *      per step: event-head p̂, ΔF^z recorded and per model, CoPs,
                                      forces; the chunk's position and aperture
                                      (* 3 (4 + n) + 2 axes for n models)
plot_acc_over_rollout(r, m)    6      gate g, p_evt, b(p) g, μ_ℓ b(p) g per block, μ_ℓ,
                                      softplus(ζ_e)
=============================  =====  ====================================================
"""
from __future__ import annotations

# the figures live in two modules; notebooks call them all as ``inspect.<name>``
from hapticwam.eval.inspect_model import (EVENT_COLORS, acc_table, acc_trace,  # noqa: F401
                                          plot_acc_over_rollout, plot_predicted_package, sample_window)
from hapticwam.eval.inspect_tactile import (SIGNED, UNITS, CodecRoundTrip, GelEncoding,  # noqa: F401
                                            codec_round_trip, encode_gel, find_window, frame_mosaic,
                                            plot_codec, plot_gel_encoding, plot_hht_inputs)
