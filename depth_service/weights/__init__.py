"""The shipped depth checkpoint (``small.pt``) and the report of the run that made it
(``small.json``); see README.md here. A package only so that the files install."""
