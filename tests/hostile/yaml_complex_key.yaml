# expect: <file>
? [a, b]
: 1
