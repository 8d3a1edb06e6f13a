//! The machine a figure is measured on, as benchmarks print it and timing probes are filed
//! under: the CPU's model name with its family and model numbers. A VM's model name alone
//! can be as bare as "AMD EPYC", which Zen 2 (family 23) and Zen 3 (family 25) machines
//! share, and probes measured on one kind must not be read as the other's.

/// This CPU, from `/proc/cpuinfo` (the target architecture's name where there is none).
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    cpu_model_from(&info).unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// `model name (family F, model M)` from the text of `/proc/cpuinfo` (its first CPU), the
/// name alone where the numbers are missing; `None` without a model name.
pub fn cpu_model_from(cpuinfo: &str) -> Option<String> {
    let first = cpuinfo.split("\n\n").next().unwrap_or("");
    let field = |key: &str| {
        first
            .lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.trim() == key)
            .map(|(_, v)| v.trim().to_string())
    };
    let name = field("model name")?;
    Some(match (field("cpu family"), field("model")) {
        (Some(family), Some(model)) => format!("{name} (family {family}, model {model})"),
        _ => name,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_is_named_with_its_family_and_model() {
        let epyc = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n\
                    model name\t: AMD EPYC\nstepping\t: 1\n\nprocessor\t: 1\ncpu family\t: 23\n\
                    model\t\t: 49\nmodel name\t: other\n";
        assert_eq!(
            cpu_model_from(epyc).as_deref(),
            Some("AMD EPYC (family 25, model 1)")
        );
        // `model` is not `model name`, whichever comes first.
        let xeon = "model name\t: Intel(R) Xeon(R) CPU @ 2.20GHz\nmodel\t\t: 85\ncpu family\t: 6\n";
        assert_eq!(
            cpu_model_from(xeon).as_deref(),
            Some("Intel(R) Xeon(R) CPU @ 2.20GHz (family 6, model 85)")
        );
        assert_eq!(
            cpu_model_from("model name\t: Some ARM core\n").as_deref(),
            Some("Some ARM core")
        );
        assert_eq!(cpu_model_from("processor\t: 0\nBogoMIPS\t: 50\n"), None);
        assert!(!cpu_model().is_empty());
    }
}
