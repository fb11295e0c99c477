# No transfer stage: the job ends after planning.
name: none
method: none
source: null
target: null
