"""What a finished study shows: statistics over seeds (`stats`: interquartile means, stratified
bootstrap intervals), the verdict and its caveats (`headline`), and the files (`write`: tables,
figures, report.md, results.csv; `html`: report.html). It reads `runtime.results` and the language
only, never an environment or a network."""
