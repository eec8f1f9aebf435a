"""``flightctl tune``: a new airframe identified, designed and verified in one command.

The paper's method end to end on a vehicle: excite it (:mod:`.session`, the flights), identify
it (:mod:`.fit`), design on it (:mod:`.designer`), check the new gains against what the model
predicts (:mod:`.verify`) and write the gains with a report (:mod:`.report`). A first gains file
for a vehicle nobody has measured comes from :mod:`.starting` (``flightctl gains new``).
"""
