# expect: <file>
name: !vigen x
