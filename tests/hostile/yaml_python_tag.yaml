# expect: <file>
name: !!python/object/apply:os.system ["touch /tmp/vigen-hostile-pwned"]
