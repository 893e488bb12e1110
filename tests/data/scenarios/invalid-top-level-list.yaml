# expect: expected a mapping at the top level, got list
- dt: 0.05
- steps: 20
