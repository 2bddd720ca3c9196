"""Reproductions of the paper's section IV figures (``heform reproduce``).

* :mod:`.convergence` — closed loop with and without encryption (μ̂_enc vs μ̂, distance errors);
* :mod:`.keylength` — Monte Carlo over key length N with step times delaying the velocity
  updates (:mod:`.asyncsim`), for this project's cryptosystem and the pure-Python integers
  (:mod:`.reference_step`);
* :mod:`.timing` — run time of Enc, Enc2, Dec and ×_C against N, with eclib where installed.

Nothing here is imported by the rest of heform; matplotlib is loaded only when plotting.
"""
