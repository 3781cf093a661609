"""The learners: each module's `train(...)`-style entry point makes an artefact (tuned gains,
FIR taps, an agent) and its `*candidates(suite, artefact)` turns the artefact into harness
candidates. Learners import `train.harness` and `train.files`, never `train.benchmark`."""
