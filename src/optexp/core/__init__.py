"""The maths core: distributions, networks, advantage estimators, normalization, second-order
optimization (optim/), guards and the exact finite-MDP theory of ch. 2-3. Imports only
:mod:`optexp.data` and :mod:`optexp.errors` of optexp."""
