//! CiA 402 device control: the statusword → state table, the controlword commands, and the
//! state transition function (used by the emulated drive; the master only reads states).

/// The states of the CiA 402 power drive state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum State {
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

/// Statusword bits.
pub mod sw {
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    pub const SWITCHED_ON: u16 = 1 << 1;
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    pub const FAULT: u16 = 1 << 3;
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Low = quick stop active.
    pub const QUICK_STOP: u16 = 1 << 5;
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    pub const WARNING: u16 = 1 << 7;
    pub const REMOTE: u16 = 1 << 9;
    pub const TARGET_REACHED: u16 = 1 << 10;
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
    /// Mask of the state bits 0, 1, 2, 3, 5, 6.
    pub const STATE_MASK_6F: u16 = 0x006F;
    /// Mask of the state bits 0, 1, 2, 3, 6 (bit 5 "don't care").
    pub const STATE_MASK_4F: u16 = 0x004F;
}

impl State {
    /// Decodes the state from a statusword with the standard masks (CiA 402 table 30):
    /// `xxxx xxxx x0xx 0000` Not ready …, `x1xx 0000` Switch on disabled, `x01x 0001` Ready,
    /// `x01x 0011` Switched on, `x01x 0111` Operation enabled, `x00x 0111` Quick stop active,
    /// `x0xx 1111` Fault reaction active, `x0xx 1000` Fault. `None` for a pattern that is none
    /// of these (a malformed statusword).
    pub const fn from_statusword(word: u16) -> Option<Self> {
        match word & sw::STATE_MASK_4F {
            0x0000 => return Some(Self::NotReadyToSwitchOn),
            0x0040 => return Some(Self::SwitchOnDisabled),
            0x000F => return Some(Self::FaultReactionActive),
            0x0008 => return Some(Self::Fault),
            _ => {}
        }
        match word & sw::STATE_MASK_6F {
            0x0021 => Some(Self::ReadyToSwitchOn),
            0x0023 => Some(Self::SwitchedOn),
            0x0027 => Some(Self::OperationEnabled),
            0x0007 => Some(Self::QuickStopActive),
            _ => None,
        }
    }

    /// The state bits (0, 1, 2, 3, 5, 6) a drive reports in this state.
    pub const fn state_bits(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x0000,
            Self::SwitchOnDisabled => 0x0040,
            Self::ReadyToSwitchOn => 0x0021,
            Self::SwitchedOn => 0x0023,
            Self::OperationEnabled => 0x0027,
            Self::QuickStopActive => 0x0007,
            Self::FaultReactionActive => 0x000F,
            Self::Fault => 0x0008,
        }
    }

    pub const fn is_fault(self) -> bool {
        matches!(self, Self::Fault | Self::FaultReactionActive)
    }

    pub const fn name(self) -> &'static str {
        match self {
            Self::NotReadyToSwitchOn => "not ready to switch on",
            Self::SwitchOnDisabled => "switch on disabled",
            Self::ReadyToSwitchOn => "ready to switch on",
            Self::SwitchedOn => "switched on",
            Self::OperationEnabled => "operation enabled",
            Self::QuickStopActive => "quick stop active",
            Self::FaultReactionActive => "fault reaction active",
            Self::Fault => "fault",
        }
    }
}

impl core::fmt::Display for State {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Controlword values the master sends (bits 0..3, 7; CiA 402 table 29).
pub mod cw {
    pub const SWITCH_ON_BIT: u16 = 1 << 0;
    pub const ENABLE_VOLTAGE_BIT: u16 = 1 << 1;
    /// Low = quick stop.
    pub const QUICK_STOP_BIT: u16 = 1 << 2;
    pub const ENABLE_OPERATION_BIT: u16 = 1 << 3;
    pub const FAULT_RESET_BIT: u16 = 1 << 7;
    pub const HALT_BIT: u16 = 1 << 8;

    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    pub const QUICK_STOP: u16 = 0x0002;
    pub const SHUTDOWN: u16 = 0x0006;
    pub const SWITCH_ON: u16 = 0x0007;
    pub const DISABLE_OPERATION: u16 = 0x0007;
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Bit 7 high; only its rising edge (after a word with bit 7 low) resets a fault.
    pub const FAULT_RESET: u16 = 0x0080;
}

/// A device control command, decoded from the controlword bits 0..3 (bit 7 low).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    Shutdown,
    /// Also "disable operation" (same bits).
    SwitchOn,
    /// "Switch on + enable operation" / "enable operation" (same bits).
    EnableOperation,
    DisableVoltage,
    QuickStop,
}

/// Decodes the command of a controlword; `None` when bit 7 is high (a fault-reset word, whose
/// effect is its rising edge, see [`fault_reset_edge`]).
pub const fn decode_controlword(word: u16) -> Option<Command> {
    if word & cw::FAULT_RESET_BIT != 0 {
        return None;
    }
    Some(if word & cw::ENABLE_VOLTAGE_BIT == 0 {
        Command::DisableVoltage
    } else if word & cw::QUICK_STOP_BIT == 0 {
        Command::QuickStop
    } else if word & cw::SWITCH_ON_BIT == 0 {
        Command::Shutdown
    } else if word & cw::ENABLE_OPERATION_BIT == 0 {
        Command::SwitchOn
    } else {
        Command::EnableOperation
    })
}

/// True when bit 7 goes 0 → 1 from `prev` to `next`: the only thing that resets a fault.
pub const fn fault_reset_edge(prev: u16, next: u16) -> bool {
    prev & cw::FAULT_RESET_BIT == 0 && next & cw::FAULT_RESET_BIT != 0
}

/// The transition a command causes (CiA 402 figure 7, transitions 2..12 and 16).
/// `stay_in_quick_stop` is true for quick stop option codes 5..8, which allow transition 16
/// (Quick stop active → Operation enabled). Automatic transitions (0, 1, 13, 14) and the fault
/// reset (15) are the drive's own business and not handled here.
pub const fn transition(state: State, cmd: Command, stay_in_quick_stop: bool) -> State {
    use Command as C;
    use State as S;
    match (state, cmd) {
        (S::SwitchOnDisabled, C::Shutdown) => S::ReadyToSwitchOn, // 2
        (S::ReadyToSwitchOn, C::SwitchOn) => S::SwitchedOn,       // 3
        (S::ReadyToSwitchOn, C::EnableOperation) => S::OperationEnabled, // 3 + 4
        (S::SwitchedOn, C::EnableOperation) => S::OperationEnabled, // 4
        (S::OperationEnabled, C::SwitchOn) => S::SwitchedOn,      // 5
        (S::SwitchedOn, C::Shutdown) => S::ReadyToSwitchOn,       // 6
        (S::ReadyToSwitchOn, C::DisableVoltage | C::QuickStop) => S::SwitchOnDisabled, // 7
        (S::OperationEnabled, C::Shutdown) => S::ReadyToSwitchOn, // 8
        (S::OperationEnabled, C::DisableVoltage) => S::SwitchOnDisabled, // 9
        (S::SwitchedOn, C::DisableVoltage | C::QuickStop) => S::SwitchOnDisabled, // 10
        (S::OperationEnabled, C::QuickStop) => S::QuickStopActive, // 11
        (S::QuickStopActive, C::DisableVoltage) => S::SwitchOnDisabled, // 12
        (S::QuickStopActive, C::EnableOperation) if stay_in_quick_stop => S::OperationEnabled, // 16
        (s, _) => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statusword_table() {
        // (statusword, state) incl. don't-care bits set, as drives send them.
        let table: [(u16, Option<State>); 20] = [
            (0x0000, Some(State::NotReadyToSwitchOn)),
            (0x0020, Some(State::NotReadyToSwitchOn)), // bit 5 is don't care
            (0x0040, Some(State::SwitchOnDisabled)),
            (0x0250, Some(State::SwitchOnDisabled)),
            (0x0060, Some(State::SwitchOnDisabled)),
            (0x0021, Some(State::ReadyToSwitchOn)),
            (0x0231, Some(State::ReadyToSwitchOn)),
            (0x0023, Some(State::SwitchedOn)),
            (0x0233, Some(State::SwitchedOn)),
            (0x0027, Some(State::OperationEnabled)),
            (0x0637, Some(State::OperationEnabled)),
            (0xFFB7, Some(State::OperationEnabled)),
            (0x0007, Some(State::QuickStopActive)),
            (0x0217, Some(State::QuickStopActive)),
            (0x000F, Some(State::FaultReactionActive)),
            (0x002F, Some(State::FaultReactionActive)),
            (0x0008, Some(State::Fault)),
            (0x0238, Some(State::Fault)),
            (0x0001, None), // ready bit without quick-stop bit: no state
            (0x0048, None), // fault with switch-on-disabled
        ];
        for (word, state) in table {
            assert_eq!(
                State::from_statusword(word),
                state,
                "statusword {word:#06x}"
            );
        }
        for s in [
            State::NotReadyToSwitchOn,
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled,
            State::QuickStopActive,
            State::FaultReactionActive,
            State::Fault,
        ] {
            assert_eq!(
                State::from_statusword(s.state_bits() | sw::VOLTAGE_ENABLED | sw::REMOTE),
                Some(s)
            );
        }
    }

    #[test]
    fn controlword_commands() {
        assert_eq!(decode_controlword(cw::SHUTDOWN), Some(Command::Shutdown));
        assert_eq!(decode_controlword(cw::SWITCH_ON), Some(Command::SwitchOn));
        assert_eq!(
            decode_controlword(cw::ENABLE_OPERATION),
            Some(Command::EnableOperation)
        );
        assert_eq!(
            decode_controlword(cw::DISABLE_VOLTAGE),
            Some(Command::DisableVoltage)
        );
        assert_eq!(decode_controlword(cw::QUICK_STOP), Some(Command::QuickStop));
        assert_eq!(decode_controlword(0x000B), Some(Command::QuickStop));
        assert_eq!(decode_controlword(0x000E), Some(Command::Shutdown));
        assert_eq!(decode_controlword(0x0008), Some(Command::DisableVoltage));
        assert_eq!(decode_controlword(cw::FAULT_RESET), None);
        assert!(fault_reset_edge(0x0000, 0x0080));
        assert!(!fault_reset_edge(0x0080, 0x0080));
        assert!(!fault_reset_edge(0x0080, 0x0000));
    }

    #[test]
    fn walk_and_quick_stop() {
        use Command as C;
        use State as S;
        let mut s = S::SwitchOnDisabled;
        for (c, want) in [
            (C::Shutdown, S::ReadyToSwitchOn),
            (C::SwitchOn, S::SwitchedOn),
            (C::EnableOperation, S::OperationEnabled),
        ] {
            s = transition(s, c, true);
            assert_eq!(s, want);
        }
        assert_eq!(transition(s, C::QuickStop, true), S::QuickStopActive);
        assert_eq!(
            transition(S::QuickStopActive, C::EnableOperation, false),
            S::QuickStopActive
        );
        assert_eq!(
            transition(S::QuickStopActive, C::EnableOperation, true),
            S::OperationEnabled
        );
        assert_eq!(
            transition(S::QuickStopActive, C::Shutdown, true),
            S::QuickStopActive
        );
        assert_eq!(
            transition(S::QuickStopActive, C::DisableVoltage, true),
            S::SwitchOnDisabled
        );
        assert_eq!(
            transition(S::SwitchOnDisabled, C::EnableOperation, true),
            S::SwitchOnDisabled
        );
        assert_eq!(transition(S::Fault, C::Shutdown, true), S::Fault);
        assert_eq!(
            transition(S::SwitchedOn, C::QuickStop, true),
            S::SwitchOnDisabled
        );
    }
}
