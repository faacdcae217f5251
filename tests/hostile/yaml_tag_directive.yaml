# expect: <file>
%TAG ! tag:example.com,2000:
---
name: !x y
