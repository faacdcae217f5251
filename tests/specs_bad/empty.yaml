# expect: 1:
