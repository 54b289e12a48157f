"""Fast training by layer dropping (thesis ch. 5, Algorithm 2; SPEC section 4).

A model is an ordered list of *units* (:mod:`.blocks`): conv units first, then dense units.
During training (:mod:`.train`) the per-unit gradient statistics of each epoch give the
score ``P_l`` (eq. 5.2, :mod:`.score`); standardised over the head's conv units (eq. 5.3)
they pick the candidates ``l_z..l_n*`` (eq. 5.4), which are dropped when the median rule
holds (``TrainConfig.rule`` / ``--rule``: the literal ``thesis`` rule or a variant,
:data:`.score.RULES`; the default is the one the benchmark picked). Dropped units form the
*tail*: it runs once over the training set and its outputs
(for residual blocks also the pending skip inputs) are cached on disk (:mod:`.cache`);
from then on only the *head* trains, on the cache. Head and tail are the full model's own
modules, so the full model -- what is validated and saved -- always holds the newest
weights.

Strategies on identical data, epochs and seeds: ``sgd`` (plain training), ``freeze``
(AutoFreeze-style: the same layers stop training but stay in the forward pass) and
``drop`` (Algorithm 2). Models (:mod:`.models`): VGG-11/16-BN, ResNet-18/50 (sized down for
CPU) and the TIMR backbone; data (:mod:`.data`): MNIST-5k, Animal-MNIST-10k, target /
background patches from tracking sequences. CLI: ``timr fasttrain`` (:mod:`.cli`).
"""
