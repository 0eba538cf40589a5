"""The speed kernels: faster ways to compute what the plain torch code computes, never other results.

Each one is tested against the plain math it replaces (``tests/unit/nets/kernels``):

* ``chunked``: a Q-ensemble's large MLP pass in cache-sized row chunks with a hand-written
  backward; tested against autograd on ``VectorizedMLP`` (outputs and gradients).
* ``member_cnn``: the per-member CNN on CPU as one autograd node; tested against the autograd
  loop over the members' grouped convolutions.
* ``precision``: ``--precision`` to the dtype a learner's heavy pass runs in; tested for the
  dtype of each setting and a bf16 product against the float32 one.
* ``allocator``: glibc malloc settings that keep freed memory for the next step (where memory
  comes from, not what is computed); tested against the default allocator's page faults.
"""
